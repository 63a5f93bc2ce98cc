"""vihe: train, evaluate and deploy VIHE (Virtual In-Hand Eye Transformer) policies.

Conventions used everywhere in the package:

* units are metres and radians (degrees only in configs and reports);
* quaternions are ``(x, y, z, w)`` at every boundary, sign-normalised so that ``w >= 0``;
* ``T_a_b`` maps coordinates in frame ``b`` into frame ``a``; camera extrinsics are camera-to-world;
* a pose is a ``(..., 7)`` tensor ``[x, y, z, qx, qy, qz, qw]`` of the gripper in the world frame.
"""

__version__ = "0.1.0"
