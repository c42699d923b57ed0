import json
import re

import cv2
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from drivers.dataset import DatasetCamera, DatasetWriter, read_camera_json
from drivers.errors import DatasetError, FrameError
from drivers.frames import Intrinsics, RGBDFrame
from tests.conftest import json_values as plain_values

K = Intrinsics(525.0, 525.0, 31.5, 23.5, 64, 48)
CAMERA = {"width": 64, "height": 48, "fx": 525.0, "fy": 525.0, "cx": 31.5, "cy": 23.5,
          "depth_scale": 1000.0}


def make_frame(frame_id="a", seed=0):
    rng = np.random.default_rng(seed)
    color = rng.integers(0, 256, (48, 64, 3), dtype=np.uint8)
    depth = (rng.integers(300, 3000, (48, 64)) / 1000.0).astype(np.float32)
    depth[:3, :3] = 0
    return RGBDFrame(color, depth, K, 0.0, frame_id)


def test_write_then_read_is_exact(tmp_path):
    writer = DatasetWriter(tmp_path, K)
    original = make_frame()
    writer.write(original)
    camera = DatasetCamera(tmp_path)
    assert camera.ids == ["a"] and camera.layout == "project"
    loaded = camera.load("a")
    np.testing.assert_array_equal(loaded.color, original.color)
    np.testing.assert_allclose(loaded.depth, original.depth, atol=1e-6)
    assert loaded.intrinsics == K
    assert json.loads((tmp_path / "camera.json").read_text()) == CAMERA
    assert camera.read().id == "a"


def write_camera(root, doc):
    root.mkdir(parents=True, exist_ok=True)
    (root / "camera.json").write_text(doc if isinstance(doc, str) else json.dumps(doc))


@pytest.mark.parametrize("doc, message", [
    ("{not json", "not valid JSON"),
    ("[1, 2]", "JSON object"),
    ({k: v for k, v in CAMERA.items() if k != "fx"}, "lacks fx"),
    ({**CAMERA, "fx": "wide"}, "camera.json"),
    ({**CAMERA, "depth_scale": 0}, "depth_scale"),
    ({**CAMERA, "width": 64.5}, "width: must be an integer in 1..65535, got 64.5"),
    ({**CAMERA, "fy": -1}, "fy: must be positive"),
    ({**CAMERA, "width": 1e999}, "inf .not finite. at width"),
    ({**CAMERA, "fx": float("nan")}, "nan .not finite. at fx"),
    ({**CAMERA, "width": 10 ** 30}, "64 bits"),
    ({**CAMERA, "width": 10 ** 6}, "width: must be an integer in 1..65535"),
    ({**CAMERA, "depth_scale": True}, "depth_scale: must be a number, got True"),
    ({**CAMERA, "distortion": [0.1, 0.2, 0.3]}, r"distortion: must be \[k1, k2, p1, p2, k3\]"),
    ({**CAMERA, "distortion": "barrel"}, "distortion: must be"),
    ({**CAMERA, "distortion": [0.1, "x", 0, 0, 0]}, "distortion: must be"),
])
def test_malformed_camera_json(tmp_path, doc, message):
    write_camera(tmp_path, doc)
    with pytest.raises(DatasetError, match=message):
        read_camera_json(tmp_path / "camera.json")


def test_camera_json_takes_a_whole_number_written_as_a_float(tmp_path):
    write_camera(tmp_path, {**CAMERA, "width": 64.0})
    assert read_camera_json(tmp_path / "camera.json").intrinsics == K


def test_camera_json_distortion_is_read_and_written_back(tmp_path):
    write_camera(tmp_path, {**CAMERA, "distortion": [-0.13, 0.09, 0.001, -0.0005, -0.02]})
    info = read_camera_json(tmp_path / "camera.json")
    assert info.intrinsics.distortion == (-0.13, 0.09, 0.001, -0.0005, -0.02)
    assert info.to_json()["distortion"] == [-0.13, 0.09, 0.001, -0.0005, -0.02]
    write_camera(tmp_path, {**CAMERA, "distortion": None})          # none, as without
    assert read_camera_json(tmp_path / "camera.json").intrinsics == K
    assert "distortion" not in read_camera_json(tmp_path / "camera.json").to_json()


def test_fields_name_the_dotted_path_and_raise_the_readers_error():
    from drivers.documents import Fields

    class Refused(ValueError):
        pass

    fields = Fields({"camera": {"range_mm": [2, 1], "fps": 30.0, "T": [[1, 0], [0]]}},
                    Refused, "rig.yaml", "a rig file")
    with pytest.raises(Refused, match=r"^rig.yaml: camera.range_mm: must be \[low, high\] "
                                      r"with low < high, got \[2, 1\]$"):
        fields.interval("camera.range_mm")
    with pytest.raises(Refused, match=r"^rig.yaml: camera.depth: missing$"):
        fields.number("camera.depth")
    assert fields.integer("camera.fps", low=1, integral_floats=True) == 30
    with pytest.raises(Refused, match=r"camera.fps: must be an integer >= 1, got 30.0$"):
        fields.integer("camera.fps", low=1)
    with pytest.raises(Refused, match=r"camera.T: must be a 2x2 matrix"):
        fields.matrix("camera.T", 2, 2)
    assert fields.has("camera.fps") and not fields.has("camera.fps.x")
    with pytest.raises(Refused, match=r"^rig.yaml: a rig file must be a YAML mapping$"):
        Fields([], Refused, "rig.yaml", "a rig file", "a YAML mapping")


def test_missing_camera_json_and_folder(tmp_path):
    with pytest.raises(DatasetError, match="missing"):
        DatasetCamera(tmp_path)
    with pytest.raises(DatasetError, match="no such dataset"):
        DatasetCamera(tmp_path / "nowhere")


json_values = st.one_of(st.none(), st.booleans(), st.integers(-10**6, 10**6),
                        st.floats(allow_nan=True, allow_infinity=True), st.text(max_size=4),
                        st.lists(st.integers(), max_size=2))


@settings(max_examples=300, deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])
@given(st.dictionaries(st.sampled_from(list(CAMERA)), json_values, max_size=7),
       st.sets(st.sampled_from(list(CAMERA)), max_size=3))
def test_camera_json_parser_never_crashes(tmp_path, replaced, dropped):
    """Valid documents with fields replaced by arbitrary JSON or dropped: a CameraInfo
    or a DatasetError, never another exception."""
    doc = {k: v for k, v in {**CAMERA, **replaced}.items() if k not in dropped}
    path = tmp_path / "camera.json"
    path.write_text(json.dumps(doc))
    try:
        info = read_camera_json(path)
    except DatasetError:
        return
    assert info.depth_scale > 0 and info.intrinsics.fx > 0 and info.intrinsics.width >= 1


@pytest.fixture
def dataset(tmp_path):
    writer = DatasetWriter(tmp_path, K)
    for index in range(3):
        writer.write(make_frame(f"{index}", index))
    return tmp_path


def test_truncated_png_is_a_frame_error(dataset):
    path = dataset / "color" / "1.png"
    path.write_bytes(path.read_bytes()[:200])
    camera = DatasetCamera(dataset)
    with pytest.raises(FrameError, match="unreadable or truncated"):
        camera.load("1")
    camera.load("0")                       # the others still load


def test_wrong_depth_size_type_and_missing_colour(dataset):
    cv2.imwrite(str(dataset / "depth" / "0.png"), np.ones((24, 32), np.uint16))
    cv2.imwrite(str(dataset / "depth" / "1.png"), np.ones((48, 64), np.uint8))
    (dataset / "color" / "2.png").unlink()
    camera = DatasetCamera(dataset)
    with pytest.raises(FrameError, match="differ in size"):
        camera.load("0")
    with pytest.raises(FrameError, match="uint16"):
        camera.load("1")
    with pytest.raises(FrameError, match="no colour"):
        camera.load("2")


def test_jpg_colour_and_grey_images(tmp_path):
    write_camera(tmp_path, CAMERA)
    (tmp_path / "color").mkdir()
    (tmp_path / "depth").mkdir()
    cv2.imwrite(str(tmp_path / "color" / "x.jpg"), np.full((48, 64), 128, np.uint8))
    cv2.imwrite(str(tmp_path / "depth" / "x.png"), np.full((48, 64), 700, np.uint16))
    frame = DatasetCamera(tmp_path).load("x")
    assert frame.color.shape == (48, 64, 3)
    assert frame.depth[0, 0] == pytest.approx(0.7)


def test_tum_folder_pairs_by_time(tmp_path):
    (tmp_path / "rgb").mkdir()
    (tmp_path / "depth").mkdir()
    rgb_lines, depth_lines = ["# colour"], ["# depth"]
    for index, t in enumerate([1.0, 1.1, 1.2]):
        cv2.imwrite(str(tmp_path / "rgb" / f"{t:.6f}.png"), np.zeros((480, 640, 3), np.uint8))
        rgb_lines.append(f"{t:.6f} rgb/{t:.6f}.png")
        td = t + 0.005 if index < 2 else t + 0.05           # the last has no partner
        cv2.imwrite(str(tmp_path / "depth" / f"{td:.6f}.png"),
                    np.full((480, 640), 5000 * (index + 1), np.uint16))
        depth_lines.append(f"{td:.6f} depth/{td:.6f}.png")
    (tmp_path / "rgb.txt").write_text("\n".join(rgb_lines) + "\n")
    (tmp_path / "depth.txt").write_text("\n".join(depth_lines) + "\n")
    camera = DatasetCamera(tmp_path)
    assert camera.layout == "tum" and camera.ids == ["1.000000", "1.100000"]
    frame = camera.load("1.100000")
    assert frame.depth[10, 10] == pytest.approx(2.0)
    assert frame.timestamp == pytest.approx(1.1)
    assert frame.intrinsics.fx == 525.0


def test_tum_lists_that_are_not_text(tmp_path):
    (tmp_path / "rgb.txt").write_bytes(b"\xff\xfe\x00garbage")
    (tmp_path / "depth.txt").write_text("")
    with pytest.raises(DatasetError, match="unreadable"):
        DatasetCamera(tmp_path)


def test_two_colour_files_for_one_frame(tmp_path):
    DatasetWriter(tmp_path, K).write(make_frame("a"))
    cv2.imwrite(str(tmp_path / "color" / "a.jpg"), np.zeros((48, 64, 3), np.uint8))
    with pytest.raises(DatasetError, match="both frame a"):
        DatasetCamera(tmp_path)


@pytest.mark.parametrize("line", ["abc", "nan rgb/a.png", "inf rgb/a.png", "1e999 rgb/a.png"])
def test_tum_bad_line(tmp_path, line):
    (tmp_path / "rgb.txt").write_text(line + "\n")
    (tmp_path / "depth.txt").write_text("")
    with pytest.raises(DatasetError, match="timestamp filename"):
        DatasetCamera(tmp_path)


# --- the safe JSON / YAML loaders ---------------------------------------------------------------


def _depth(value) -> int:
    if isinstance(value, dict | list):
        children = value.values() if isinstance(value, dict) else value
        return 1 + max((_depth(c) for c in children), default=0)
    return 0


@settings(max_examples=300, deadline=None)
@given(plain_values, st.booleans())
def test_json_loader_returns_the_document_or_a_document_error(value, allow_nonfinite):
    import math

    from drivers.documents import MAX_DEPTH, DocumentError, parse_json

    text = json.dumps(value)
    try:
        parsed = parse_json(text, allow_nonfinite)
    except DocumentError as exc:
        assert "\n" not in str(exc)
        floats = [v for v in _leaves(value) if isinstance(v, float)]
        integers = [v for v in _leaves(value) if isinstance(v, int) and not isinstance(v, bool)]
        strings = [v for v in _leaves(value) if isinstance(v, str)]
        assert (any(not math.isfinite(v) for v in floats) and not allow_nonfinite
                or any(abs(v) >= 2 ** 63 for v in integers) or _depth(value) > MAX_DEPTH
                or any(not _encodable(s) for s in strings)), str(exc)
        return
    assert json.dumps(parsed) == text                 # the same document, NaN included


def _leaves(value):
    if isinstance(value, dict):
        yield from value.keys()
        for child in value.values():
            yield from _leaves(child)
    elif isinstance(value, list):
        for child in value:
            yield from _leaves(child)
    else:
        yield value


def _encodable(text: str) -> bool:
    try:
        text.encode("utf-8")
    except UnicodeEncodeError:
        return False
    return True


@settings(max_examples=300, deadline=None)
@given(st.one_of(st.binary(max_size=200), st.text(max_size=200),
                 st.text(alphabet="[]{}:,\"0123456789-eE.naNIfity \\u", max_size=200)))
def test_loaders_never_raise_anything_but_their_error_on_arbitrary_input(data):
    import yaml

    from drivers.documents import DocumentError, check_tree, parse_json, parse_yaml

    for parse in (parse_json, parse_yaml):
        try:
            document = parse(data)
        except DocumentError as exc:
            assert "\n" not in str(exc)
            continue
        assert check_tree(document, allow_nonfinite=True) is document
    # What PyYAML itself dumps comes back whole.
    if isinstance(data, str):
        try:
            assert parse_yaml(yaml.safe_dump({"value": data}))["value"] == data
        except DocumentError as exc:                 # PyYAML refuses some characters
            assert "special characters" in str(exc) or "unacceptable" in str(exc)


@settings(max_examples=200, deadline=None)
@given(plain_values)
def test_yaml_loader_round_trips_plain_documents(value):
    import math

    import yaml

    from drivers.documents import DocumentError, parse_yaml

    try:
        text = yaml.safe_dump(value)
    except yaml.YAMLError:
        return
    try:
        parsed = parse_yaml(text)
    except DocumentError as exc:
        assert any(isinstance(v, int) and not isinstance(v, bool) and abs(v) >= 2 ** 63
                   or isinstance(v, str) and not _encodable(v) for v in _leaves(value)) \
            or "special characters" in str(exc) or "unacceptable" in str(exc), str(exc)
        return
    if not any(isinstance(v, float) and math.isnan(v) for v in _leaves(value)):
        assert parsed == value


@pytest.mark.parametrize("text, reason", [
    ("[" * 100_000 + "]" * 100_000, "nested deeper than 64 levels"),
    ('{"width": ' + "9" * 5000 + "}", "integer of 5000 digits"),
    ('{"width": 1e400}', "inf (not finite) at width"),
    ('{"a": {"b": [0, NaN]}}', "nan (not finite) at a.b[1]"),
    ('{"a": "\\ud800"}', "not valid Unicode"),
    (b"\xff\xfe{}", "not UTF-8"),
])
def test_camera_json_refuses_hostile_documents(tmp_path, text, reason):
    path = tmp_path / "camera.json"
    path.write_bytes(text if isinstance(text, bytes) else text.encode())
    with pytest.raises(DatasetError, match=re.escape(reason)):
        read_camera_json(path)


@pytest.mark.parametrize("text, reason", [
    ("[" * 100_000 + "]" * 100_000, "nested deeper than 64 levels"),
    ("{a: " * 10_000 + "1" + "}" * 10_000, "nested deeper than 64 levels"),
    ("".join("  " * i + "-\n" for i in range(3000)), "nested deeper than 64 levels"),
    ("kind: " + "9" * 5000, "integer of 5000 characters"),
    ("kind: 0x" + "f" * 30, "does not fit in 64 bits"),
    ("kind: " + "1:" * 3000 + "1", "does not fit in 64 bits"),
    ("kind: 2001-13-45", "month must be in 1..12"),
    ("a: &a [*a]", "refers to itself"),
    ("a: !!python/object/apply:os.system [ls]", "could not determine a constructor"),
])
def test_rig_file_refuses_hostile_documents(tmp_path, text, reason):
    from drivers.rigs import RigError, load_rig

    path = tmp_path / "rig.yaml"
    path.write_text(text)
    with pytest.raises(RigError, match=re.escape(reason)) as caught:
        load_rig(path)
    assert "\n" not in str(caught.value)


def test_a_rig_file_of_many_aliases_is_read_in_linear_time(tmp_path):
    """A 'billion laughs' file: 9^12 leaves by aliases. It is a shallow tree of shared
    lists, so the loader passes it, and the validator's message shows a bounded repr."""
    from drivers.rigs import RigError, load_rig

    text = "x0: &x0 [a, a, a, a, a, a, a, a, a]\n" + "".join(
        f"x{i}: &x{i} [" + ", ".join([f"*x{i - 1}"] * 9) + "]\n" for i in range(1, 12))
    path = tmp_path / "rig.yaml"
    path.write_text(text + "kind: *x11\n")
    with pytest.raises(RigError, match=r"kind: must be one of scara, dobot, got \[\[\[") as caught:
        load_rig(path)
    assert len(str(caught.value)) < 200


@settings(max_examples=200, deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(plain_values)
def test_rig_parser_returns_a_rig_or_a_rig_error(tmp_path, value):
    """A valid rig file with one field replaced by an arbitrary YAML value."""
    import yaml

    from drivers.rigs import RIGS_DIR, RigError, RigSpec, load_rig

    doc = yaml.safe_load((RIGS_DIR / "vicra.yaml").read_text())
    sections = sorted(k for k, v in doc.items() if isinstance(v, dict))
    section = sections[len(json.dumps(value, default=str)) % len(sections)]
    field = sorted(doc[section])[0]
    doc[section][field] = value
    path = tmp_path / "rig.yaml"
    try:
        path.write_text(yaml.safe_dump(doc))
    except yaml.YAMLError:
        return
    try:
        assert isinstance(load_rig(path), RigSpec)
    except RigError as exc:
        assert "\n" not in str(exc)
