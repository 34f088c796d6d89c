# The virtual lab's experiment: a torque staircase on motor/torque_command (zero-order hold),
# published by torque_profile_node, recorded with the plant topics. The lab holds out the
# last part (after the identification window) to score the twin.
/**:
  ros__parameters:
    torque_profile_times: [0.0, 4.0, 8.0]     # [s]
    torque_profile_values: [0.16, 0.20, 0.13]  # [N m]
    duration: 12.0                             # [s]; the motor is off afterwards
