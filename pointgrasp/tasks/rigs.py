"""Opening a rig by name for the commands: the simulated one, or hardware through the drivers."""

from __future__ import annotations

from dataclasses import dataclass

from drivers.frames import Camera
from drivers.rigs import RigSpec, load_rig
from drivers.robots.base import Robot
from pointgrasp.errors import UsageError


@dataclass
class OpenRig:
    """A rig ready to use: its description, ``Robot`` and ``Camera``; ``sim`` is the
    simulator (for ground truth in reports) or None on hardware."""

    spec: RigSpec
    robot: Robot
    camera: Camera
    sim: object | None = None

    def close(self) -> None:
        try:
            self.robot.close()
        finally:
            self.camera.close()

    def __enter__(self) -> OpenRig:
        return self

    def __exit__(self, exc_type, exc, traceback) -> None:
        # Leaving on an exception (a fault, bad input found late, a signal): stop the arm
        # before anything else, so it does not go on with what it has queued.
        try:
            if exc_type is not None:
                self.robot.stop()
        finally:
            self.close()


def open_rig(name: str, seed: int = 0, profile: str = "realistic", *, port: str | None = None,
             camera: str | None = None, baudrate: int | None = None,
             camera_options: dict | None = None, objects: int = 0, targets: int = 0
             ) -> OpenRig:
    """``sim`` / ``sim:dobot`` / ``sim:FILE.yaml``: a simulated rig with ``objects`` random
    objects and ``targets`` target markers on its table; ``vicra`` / ``dobot`` /
    ``FILE.yaml``: hardware, which needs ``port`` and ``camera``."""
    if name == "sim" or name.startswith("sim:"):
        from drivers.sim import SimRig

        sim = SimRig(load_rig(name.partition(":")[2] or "vicra"), seed=seed, profile=profile,
                     objects=objects, targets=targets)
        return OpenRig(sim.rig, sim.robot, sim.camera, sim)
    spec = load_rig(name)
    if port is None or camera is None:
        raise UsageError(f"--rig {name} drives hardware: give --port and --camera (or use "
                         f"--rig sim)")
    from drivers.cameras import open_camera

    if spec.kind == "scara":
        from drivers.robots.marlin import MarlinRobot as robot_class
    else:
        from drivers.robots.dobot import DobotRobot as robot_class
    options = {} if baudrate is None else {"baudrate": baudrate}
    robot = robot_class(spec, port, **options)
    try:
        return OpenRig(spec, robot, open_camera(camera, **(camera_options or {})))
    except BaseException:
        robot.close()
        raise
