"""Safety filters and MPC: the SER projection, the CBF filter (:mod:`~safectrl.control.filters`),
the safety layer (:mod:`~safectrl.control.safety_layer`) and nonlinear MPC
(:mod:`~safectrl.control.mpc`)."""
