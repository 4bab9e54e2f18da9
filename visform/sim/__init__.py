"""The closed loop and its seams: scenarios, the fixed-step loop, sensing
(ideal or camera), actuation, perception, safety stages and faults."""
