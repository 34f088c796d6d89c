# Paper Sec. 3.1 simulation values (Kamamichi & Furuta), SI units.
/**:
  ros__parameters:
    M: 0.2            # board mass [kg]
    m: 0.2            # slider (internal) mass [kg]
    r: 0.025          # crank length [m]
    l: 0.085          # connecting rod length [m]
    I: 2.0e-5         # crank disk + motor shaft inertia [kg m^2]
    d_c: 0.01         # crank viscous coefficient [N m s]
    g: 9.81           # gravity [m/s^2]
    mu: 0.3           # kinetic friction coefficient board-floor
    mu_s: 0.3         # static friction coefficient (paper: equal to mu)
    slider_angle: 0.5235987755982988   # pi/6 [rad]
    torque: 0.3       # constant crank torque u [N m]
