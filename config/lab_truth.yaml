# The virtual lab's hidden truth (`virtual_lab` / `bash run.sh` default).
#
# truth_board: the board that ev3_emulator and natnet_emulator stand in front of. It is NOT
# the twin (config/paper_experiment.yaml): M, m and mu differ and one effect of
# docs/interfaces.md is on (here viscous_friction: a board-floor drag c * x1dot). The pipeline does not read this
# file; only the lab's truth_board process does, and the report compares the doctor's cause
# with it at the end. `virtual_lab --effect ID --seed N` draws another truth instead.
#
# virtual_lab: the instruments: the DC motor at the crank (the same model in the EV3 emulator
# and in motor_driver_node), the mocap rate, noise and where its markers sit.
truth_board:
  ros__parameters:
    M: 0.118
    m: 0.063
    r: 0.025
    l: 0.085
    I: 2.0e-5
    d_c: 0.01
    g: 9.81
    mu: 0.092
    viscous_friction: 0.45               # [N s/m] the hidden effect
    slider_angle: 0.3490658503988659   # pi/9 [rad]
virtual_lab:
  ros__parameters:
    motor_stall_torque: 0.3           # [N m] at 100 % power (1 % power = 3 mN m)
    motor_no_load_rpm: 1800.0         # [rpm] (fast: little back-EMF to compensate)
    mocap_rate: 120.0                 # [Hz]
    mocap_noise: 2.0e-4               # [m] std per axis
    mocap_latency: 0.004              # [s] capture -> transmit
    board_marker_offset: [0.04, 0.0, 0.06]     # [m] from the crank axis
    slider_marker_offset: [0.006, 0.0, 0.012]  # [m] from the slider centre
    noise_seed: 0
