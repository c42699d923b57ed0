"""A recording wrapper around the real SimArm, shared by the firmware and driver tests."""


class ArmProbe:
    """The real SimArm, with a record of every call firmware made to move it."""

    def __init__(self, arm):
        self._arm = arm
        self.calls: list[tuple] = []

    def __getattr__(self, name):
        return getattr(self._arm, name)

    def move_steps(self, steps, duration_s, **options):
        self.calls.append(("move_steps", dict(steps), duration_s))
        self._arm.move_steps(steps, duration_s, **options)

    def set_tool(self, angle):
        self.calls.append(("set_tool", angle))
        self._arm.set_tool(angle)

    def set_gripper(self, width):
        self.calls.append(("set_gripper", width))
        self._arm.set_gripper(width)

    def halt(self):
        self.calls.append(("halt",))
        self._arm.halt()

    def moves(self) -> list[tuple[dict, float]]:
        return [(c[1], c[2]) for c in self.calls if c[0] == "move_steps"]
