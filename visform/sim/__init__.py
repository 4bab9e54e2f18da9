"""The closed loop and its seams: scenarios, the fixed-step loop, sensing
(ideal or camera), the controller, actuation, perception, safety stages and
faults.

Modules: ``scenario``, ``loop``, ``sensing``, ``camera_sensing`` and
``ssl_sensing`` (another program's SSL-Vision packets),
``perception``, ``controller`` (the loop's Controller protocol and the seed's
controller), ``actuation``, ``safety``, and the package ``faults``."""
