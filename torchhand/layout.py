"""The hand's fixed layout: names and counts of segments, joints, keypoints and pose parameters, pose slices.

Every tensor of the package that has a segment, joint, keypoint or parameter axis uses the orders below, and
every module takes its sizes and slices from here instead of writing the numbers out.

Pose layout ``(..., D)``, ``D = NUM_PARAMS = 27``: ``pose[..., PALM_T]`` the palm centre (metres, world),
``pose[..., PALM_R]`` the palm orientation (axis-angle, world), ``pose[..., JOINTS]`` the 21 joint angles
(radians) in :data:`JOINT_NAMES` order.
"""

from __future__ import annotations

__all__ = [
    "DIGITS",
    "PHALANGES",
    "SEGMENT_NAMES",
    "KEYPOINT_NAMES",
    "KEYPOINT_FRAMES",
    "JOINT_NAMES",
    "PARAM_NAMES",
    "PALM_KEYPOINTS",
    "NUM_SEGMENTS",
    "NUM_COMPONENTS",
    "NUM_JOINTS",
    "NUM_KEYPOINTS",
    "NUM_PARAMS",
    "NUM_PALM",
    "PALM_T",
    "PALM_R",
    "PALM",
    "JOINTS",
]

#: the five digits, thumb first
DIGITS = ("thumb", "index", "middle", "ring", "little")
#: the three segments of a digit, from the palm out (the thumb's: metacarpal, proximal, distal phalanx)
PHALANGES = ("proximal", "middle", "distal")
#: the 16 segments, the order of every ``(..., K, ...)`` segment axis: the palm, then each digit's three
SEGMENT_NAMES = ("palm",) + tuple(f"{d}_{p}" for d in DIGITS for p in PHALANGES)
#: the 21 keypoints in the field's order: wrist; thumb CMC, MCP, IP, tip; each finger's MCP, PIP, DIP, tip
KEYPOINT_NAMES = ("wrist", "thumb_cmc", "thumb_mcp", "thumb_ip", "thumb_tip") + tuple(
    f"{d}_{j}" for d in DIGITS[1:] for j in ("mcp", "pip", "dip", "tip")
)
#: frames of the URDF whose origins are the 21 keypoints, in keypoint order
KEYPOINT_FRAMES = ("wrist",) + tuple(f"{d}_{p}" for d in DIGITS for p in PHALANGES + ("tip",))
_THUMB_JOINTS = ("thumb_cmc_abd", "thumb_cmc_flex", "thumb_mcp_abd", "thumb_mcp_flex", "thumb_ip")
#: the 21 revolute joints, in the URDF's (depth-first) order
JOINT_NAMES = _THUMB_JOINTS + tuple(f"{d}_{j}" for d in DIGITS[1:] for j in ("mcp_abd", "mcp_flex", "pip", "dip"))
#: the 27 pose parameters
PARAM_NAMES = ("palm_x", "palm_y", "palm_z", "palm_rx", "palm_ry", "palm_rz") + JOINT_NAMES
#: keypoints fixed in the palm (wrist, thumb CMC, the four MCPs): they place the palm rigidly
PALM_KEYPOINTS = (0, 1, 5, 9, 13, 17)

NUM_SEGMENTS = len(SEGMENT_NAMES)  # 16 = K, the segment Gaussians
NUM_COMPONENTS = NUM_SEGMENTS + 1  # 17: the segments and the uniform outlier component, last
NUM_JOINTS = len(JOINT_NAMES)  # 21
NUM_KEYPOINTS = len(KEYPOINT_NAMES)  # 21 = J
NUM_PARAMS = len(PARAM_NAMES)  # 27 = D
NUM_PALM = 6  # palm translation and rotation

PALM_T = slice(0, 3)  # palm centre
PALM_R = slice(3, 6)  # palm axis-angle
PALM = slice(0, NUM_PALM)  # both
JOINTS = slice(NUM_PALM, NUM_PARAMS)  # the joint angles
