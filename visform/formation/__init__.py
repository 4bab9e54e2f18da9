"""Formation stage: the error model and Jacobian (seed eqs. 1-2), the formation
law (eqs. 3, 13) and the per-robot speed and heading laws (eqs. 7, 9, 18, 19).
In: measured poses and the desired formation. Out: voltages (n, 2)."""
