"""visform: vision-in-the-loop formation control of non-holonomic mobile robots.

Data flow: world (pymunk) -> camera (homography, render, effects) -> vision
(segment, blobs, bar pairs, pose) -> estimation (alpha-beta, online Jacobians)
-> formation (error, formation law, robot laws) -> voltages -> world.
"""

__version__ = "0.1.0"
