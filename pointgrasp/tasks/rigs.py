"""Opening a rig by name for the commands: the simulated one, or hardware through the drivers."""

from __future__ import annotations

from dataclasses import dataclass, field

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
    also_close: list = field(default_factory=list)
    """What else the rig holds open (a simulated board, what follows its pins), closed last."""

    def close(self) -> None:
        try:
            self.robot.close()
        finally:
            try:
                self.camera.close()
            finally:
                for thing in self.also_close:
                    thing.close()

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
             camera_options: dict | None = None, objects: int = 0, targets: int = 0,
             firmware: str | None = None) -> OpenRig:
    """``sim`` / ``sim:dobot`` / ``sim:FILE.yaml``: a simulated rig with ``objects`` random
    objects and ``targets`` target markers on its table (``firmware="marlin"``: driven by
    the real driver on real Marlin on a simulated board); ``vicra`` / ``dobot`` /
    ``FILE.yaml``: hardware, which needs ``port`` and ``camera``."""
    if name == "sim" or name.startswith("sim:"):
        from drivers.sim import SimRig

        sim = SimRig(load_rig(name.partition(":")[2] or "vicra"), seed=seed, profile=profile,
                     objects=objects, targets=targets)
        if firmware is None:
            return OpenRig(sim.rig, sim.robot, sim.camera, sim)
        try:
            return on_firmware(sim, firmware)
        except BaseException:
            sim.close()
            raise
    if firmware is not None:
        raise UsageError("--firmware puts real firmware under the simulated rig: use --rig sim")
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


FIRMWARE = {"scara": "marlin", "dobot": "open-dobot"}    # what each kind of rig runs
# Reply timeouts (s) on a simulated board: it needs a whole core, and on a machine loaded
# past its cores it runs at a fraction of real time (0.2x seen at a load of 10 on 2 cores).
# Only a hang waits this long, so a generous bound costs nothing on a healthy run.
SIMULATED_BOARD_TIMEOUT_S = {"marlin": 30.0, "open-dobot": 5.0}


def on_firmware(sim, firmware: str) -> OpenRig:
    """The simulated rig with the real driver on the real firmware of a simulated board,
    whose outputs turn the simulated arm (:mod:`drivers.sim.pin_follower`)."""
    if FIRMWARE[sim.rig.kind] != firmware:
        raise UsageError(f"--firmware {firmware} does not drive the {sim.rig.name} rig: it "
                         f"runs {FIRMWARE[sim.rig.kind]}")
    from drivers.sim import boards
    from drivers.sim.arduino_port import ResettingPort
    from drivers.sim.pin_follower import FollowingCamera, PinFollower, dobot_pins, marlin_pins

    if firmware == "marlin":
        from drivers.robots.marlin import MarlinRobot as robot_class
        from drivers.robots.marlin_config import marlin_settings, render_settings

        board = boards.marlin_board(render_settings(marlin_settings(sim.rig)))
        pins = marlin_pins(sim.arm.joints)
    else:
        from drivers.robots.dobot import DobotRobot as robot_class

        board, pins = boards.dobot_board(), dobot_pins()
    follower = PinFollower(sim.arm, board, pins)
    port = None
    try:
        # The board restarts as the driver opens its port, as an Arduino resets: the driver
        # sees the boot banner, and a board halted by M112 comes back on the next connection.
        port = ResettingPort(board)
        timeout_s = SIMULATED_BOARD_TIMEOUT_S[firmware]
        robot = robot_class(sim.rig, port.port, timeout_s=timeout_s,
                            boot_timeout_s=max(timeout_s, 10.0))   # a boot of about 1 s, slowed
    except BaseException:
        for part in (port, follower, board):
            if part is not None:
                part.close()
        raise
    return OpenRig(sim.rig, robot, FollowingCamera(sim.camera, follower), sim,
                   also_close=[port, follower, board, sim])
