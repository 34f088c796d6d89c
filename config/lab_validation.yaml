# The virtual lab's held-out validation run: another torque staircase, recorded after the
# identification run; identify and doctor never see it. The twins' open-loop predictions of
# this run give the held-out RMSE of the report.
/**:
  ros__parameters:
    torque_profile_times: [0.0, 3.0, 6.0]      # [s]
    torque_profile_values: [0.18, 0.14, 0.21]  # [N m]
    duration: 9.0                              # [s]
