# Dobot Arm V1.0 (paper 001). Lengths in mm, angles in degrees. The robot frame R: z up
# along the base axis, origin where it meets the table's nominal plane, x forward at base = 0.
# rear_arm is measured from vertical (forward positive), forearm from horizontal (down
# positive); the parallelogram keeps the tool vertical.
name: dobot
kind: dobot
links_mm: {base_height: 103, rear_arm: 135, forearm: 160, tool_reach: 55, tool_drop: 40}
joints:                               # open-dobot joint order
  base:     {unit: deg, limits: [-90, 90], start: 0, steps_per_unit: 88.889,
             microsteps: 16, backlash: 0.25, max_speed: 60, holding_torque_nm: 6}
  rear_arm: {unit: deg, limits: [-5, 85], start: 30, steps_per_unit: 88.889,
             microsteps: 16, backlash: 0.25, max_speed: 60, holding_torque_nm: 8}
  forearm:  {unit: deg, limits: [-10, 80], start: 30, steps_per_unit: 88.889,
             microsteps: 16, backlash: 0.25, max_speed: 60, holding_torque_nm: 6}
initial_position_spread: {deg: 2, mm: 0}      # its accelerometers give the start to ~2 deg
tool: {limits_deg: [0, 180]}
gripper: {max_width_mm: 60, finger_force_n: 10, finger_length_mm: 40}
marker: {id: 0, dictionary: DICT_4X4_50, size_mm: 35, height_above_tool_tip_mm: 75}
camera:                               # on a stand beside the arm, eye-to-hand
  model: Orbbec Astra S
  resolution: [640, 480]
  horizontal_fov_deg: 60
  range_mm: [350, 2500]
  position_mm: [230, -340, 640]
  pan_deg: 90                         # looking along +y, toward the arm
  tilt_deg: 55
workspace:
  radius_mm: [170, 290]
  angle_deg: [-50, 50]
