# VICRA: the SCARA arm of paper 002 (section 5.1). Lengths in mm, angles in degrees.
# The robot frame R: z along the shoulder axis (up), origin where that axis meets the
# table's nominal plane, x along the arm at shoulder = 0.
name: vicra
kind: scara
links_mm: {a1: 300, a2: 300}          # shoulder-elbow, elbow-wrist (joint 4 axis)
column_height_mm: 750                 # the column that carries the vertical joint
tool_length_mm: 150                   # from the underside of link 2 to the fingertips
joints:                               # firmware axis order: X = shoulder, Y = elbow, Z = z
  shoulder: {unit: deg, limits: [-120, 120], start: 0, steps_per_unit: 44.444,
             microsteps: 16, backlash: 0.25, max_speed: 60, holding_torque_nm: 12}
  elbow:    {unit: deg, limits: [-140, 140], start: 90, steps_per_unit: 44.444,
             microsteps: 16, backlash: 0.25, max_speed: 60, holding_torque_nm: 6}
  z:        {unit: mm, limits: [0, 550], start: 250, steps_per_unit: 400,
             microsteps: 16, backlash: 0.02, max_speed: 40, holding_force_n: 400}
initial_position_spread: {deg: 8, mm: 20}   # how far the true start is from `start`
tool: {limits_deg: [0, 180]}          # the joint-4 servo
gripper: {max_width_mm: 100, finger_force_n: 20, finger_length_mm: 60}
marker: {id: 0, dictionary: DICT_4X4_50, size_mm: 40, height_above_tool_tip_mm: 180}
camera:                               # Orbbec Astra S on a pan-tilt head on top of the column
  model: Orbbec Astra S
  resolution: [640, 480]
  horizontal_fov_deg: 60
  range_mm: [350, 2500]
  position_mm: [-30, 0, 950]
  pan_deg: 0                          # about the robot's z, 0 = looking along +x
  tilt_deg: 60                        # down from horizontal
workspace:                            # where objects and target markers are placed
  radius_mm: [280, 540]
  angle_deg: [-45, 45]
