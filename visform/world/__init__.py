"""World stage: the pymunk arena and differential-drive robots whose motors obey
seed eq. (6). In: left/right voltages (n, 2). Out: true poses (n, 3) in metres
and radians. The only package that imports pymunk."""
