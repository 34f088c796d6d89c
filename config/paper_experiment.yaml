# Paper Sec. 3.2 identified LEGO EV3 board, SI units; the rest as Sec. 3.1.
/**:
  ros__parameters:
    M: 0.111
    m: 0.059
    r: 0.025
    l: 0.085
    I: 2.0e-5
    d_c: 0.01
    g: 9.81
    mu: 0.08
    mu_s: 0.08
    slider_angle: 0.3490658503988659   # pi/9 [rad]
    torque: 0.182
