"""Applications over many frames or trials: batch processing, the benchmark, the experiments."""
