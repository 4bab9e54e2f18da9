"""Formation stage: the error model and Jacobian (seed eqs. 1-2), the formation
law (eqs. 3, 13) and the per-robot speed and heading laws (eqs. 7, 9, 18, 19).
In: measured poses and the desired formation. Out: voltages (n, 2).

Modules: ``error_model`` (y(xi), J, O(n) J^-1), ``law`` (K(e), xi_r'),
``robot_laws`` (``RobotLaws``: v_r, phi_r and their rates, eqs. 7/9 or 18/19,
saturation), ``step`` (``control_step``: one control step of the whole
formation, both of them), ``barrier`` (the control-barrier-function filter
on xi_r'), ``plan`` (the desired formation over time and the slot
assignment), ``shapes`` (named formation shapes), ``paths`` (centroid
paths)."""
