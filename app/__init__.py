"""Supervisory control station for circular needle driving with a da Vinci PSM.

Frames and units, once for the whole package: every length is in metres and every angle in
radians. ``T_a_b`` is a 4x4 homogeneous transform that maps coordinates in frame ``b`` into
frame ``a``; ``Ts_a_b`` is a batch of them. ``cam`` is the left endoscope camera's optical
frame (x right, y down, z forward), ``rcm`` an arm's DH frame 0 at its remote centre of motion,
``tip`` the gripper-tip frame of the paper's eqs. 1-2.
"""

__version__ = "0.1.0"
