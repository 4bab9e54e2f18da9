"""Estimation stage: alpha-beta (g-h) filters on image poses and online
estimation of the image Jacobians J_v, J_phi (seed eqs. 17-20). In: raw
measurements and applied voltages. Out: filtered poses, rates and Jacobians.

Modules: ``alphabeta`` (the pose filters, vectorised over robots),
``jacobian`` (the J_v, J_phi estimator), ``spec`` (a scenario's
``[estimation]`` table)."""
