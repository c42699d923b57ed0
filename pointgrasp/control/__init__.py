"""Control: backlash compensation, the SCARA relative servo and the Dobot IK servo.

Turns tracked marker positions into joint moves; imports markers and perception.
"""
