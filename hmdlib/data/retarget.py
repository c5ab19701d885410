"""Retarget BVH motion onto the SMPL-22 mean skeleton.

Copying BVH rotations onto SMPL is wrong: the source rest poses are not T-poses and the local joint
frames differ (Bandai bones run along their local x axis). Instead, for every frame t and SMPL joint j,
with ``S_j(t)`` the source global rotation of j's *rotation source* joint:

1. **Calibrated rotation transfer**: ``G_j(t) = S_j(t) C_j``, with the constant calibration
   ``C_j = S_j(ref)^T G_j(ref)`` that maps a neutral source reference pose onto a neutral SMPL pose
   ``G(ref)`` (:func:`_reference_pose`): SMPL's own rest shape for the spine, neck, head, collars, wrists
   and feet (identity local rotations), minimal-twist rotations onto the source bones for the limbs.
   The reference is the BVH rest pose where that is a T-pose (CMU); Bandai's rest pose has every bone
   along +x, so its map carries a measured neutral standing pose (:data:`SkeletonMap.reference_pose`).
2. **Limb alignment** (:data:`ALIGNED_JOINTS`: hips, knees, ankles, shoulders, elbows): ``G_j`` is turned
   by the minimal rotation that lays the SMPL rest bone ``o_j`` (j to its primary child) exactly onto the
   source bone ``d_j(t)``; on rigid source bones this is the identity up to rounding.
3. A joint driven by the same source joint as its primary child (Bandai's spine1, spine2: one source
   bone) takes half of the calibrated rotation from its parent, so the bend is shared.
4. ``local = global_to_local_rotations(G)``; the root position is the SMPL-shaped pelvis point that moves
   rigidly with the source root (:func:`_pelvis_offset`), in metres.

Why the spine is not fitted to the rig's bones: the rigs' torso joints do not sit where SMPL's do (SMPL's
spine3 is 25 degrees forward of spine2, its head joint 38 degrees forward of the neck axis; Bandai's
Spine-Chest-Neck-Head are collinear when standing). Laying every SMPL bone along the rig's
(``torso="follow"``) bends SMPL's spine3 and neck by 40-60 degrees in ordinary standing and walking;
the default ``torso="natural"`` keeps SMPL's neutral spine shape and moves it with the source, so the
torso bones differ from the rig's by a constant in the body frame instead.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from hmdlib.data.bvh_parser import BvhData, bvh_forward_kinematics, bvh_pose_forward_kinematics
from hmdlib.data.motion import MotionSequence, Provenance
from hmdlib.errors import MotionDataError
from hmdlib.geometry import so3
from hmdlib.skeleton import JOINT_NAMES, NUM_JOINTS, PARENTS, Skeleton, global_to_local_rotations

FINGERPRINT_MODULES = ("hmdlib.geometry.so3",)
"""Modules outside hmdlib.data whose code decides this one's numbers: part of the real-data cache key
(:func:`hmdlib.data.cache.code_fingerprint`), so that editing them rebuilds imported data."""

__all__ = [
    "SkeletonMap",
    "SKELETON_MAPS",
    "SKELETON_FAMILIES",
    "detect_skeleton_map",
    "retarget_bvh",
    "retarget_global_rotations",
    "bone_direction_errors",
    "BANDAI_LICENCE",
    "CMU_LICENCE",
]

BANDAI_LICENCE = "CC BY-NC 4.0"
CMU_LICENCE = "CMU mocap (free for research and commercial use, acknowledge mocap.cs.cmu.edu)"

# Primary child of each SMPL joint: the bone that fixes its direction (None: orientation only).
PRIMARY_CHILD: tuple[int | None, ...] = (
    3, 4, 5, 6, 7, 8, 9, 10, 11, 12, None, None, 15, 16, 17, None, 18, 19, 20, 21, None, None,
)  # fmt: skip


# Limb joints whose bone to the primary child is laid exactly onto the source bone (hips, knees, ankles,
# collars, shoulders, elbows); the others (pelvis, spine, neck, head, wrists, feet) take the calibrated
# source rotation as it is, so SMPL keeps its own spine curvature and head carriage.
ALIGNED_JOINTS: frozenset[int] = frozenset({1, 2, 4, 5, 7, 8, 16, 17, 18, 19})
TORSO_JOINTS: frozenset[int] = frozenset({3, 6, 9, 12, 13, 14})
"""Spine, neck and collar joints: rotation transfer with ``torso="natural"``, aligned with ``"follow"``."""
TORSO_MODES = ("natural", "follow")


def aligned_joints(torso: str = "natural") -> frozenset[int]:
    """SMPL joints whose primary bone is laid exactly onto the source bone, for a ``torso`` mode.

    ``"natural"``: the limbs only (:data:`ALIGNED_JOINTS`); the spine, neck and collars keep SMPL's rest
    shape relative to the calibrated source rotations (natural local rotations; their bones differ from the
    source rig's by a constant in the body frame). ``"follow"``: also :data:`TORSO_JOINTS`, so every chain
    bone points exactly along the rig's (local spine and neck rotations then absorb the difference
    between the rig's joint layout and SMPL's: 25-55 degrees on Bandai and CMU).
    """
    if torso not in TORSO_MODES:
        raise MotionDataError(f"torso must be one of {TORSO_MODES}, got {torso!r}")
    return ALIGNED_JOINTS if torso == "natural" else ALIGNED_JOINTS | TORSO_JOINTS


@dataclass(frozen=True)
class SkeletonMap:
    """How one source skeleton maps onto SMPL-22.

    rotation_source[j]: source joint whose global rotation drives SMPL joint j (twist / orientation).
    position_source[j]: source joints whose mean position stands for SMPL joint j (two names give a
    virtual joint between them, for SMPL's spine2 on Bandai).
    scale: metres per file unit. dataset, licence: provenance tags.
    reference_pose: (joint name, intrinsic ZXY Euler angles in degrees) local rotations that put the
    source skeleton into a standing pose (joints not listed keep the BVH rest rotation, identity); the
    calibration is computed from it once per skeleton.
    """

    name: str
    rotation_source: tuple[str, ...]
    position_source: tuple[tuple[str, ...], ...]
    scale: float
    dataset: str
    licence: str
    reference_pose: tuple[tuple[str, tuple[float, float, float]], ...] = ()

    def required_joints(self) -> set[str]:
        return set(self.rotation_source) | {n for names in self.position_source for n in names}


def _map(name, pairs, scale, dataset, licence, positions=None, reference_pose=()):
    rot = tuple(pairs[j] for j in JOINT_NAMES)
    pos = tuple(tuple((positions or {}).get(j, (pairs[j],))) for j in JOINT_NAMES)
    return SkeletonMap(name, rot, pos, scale, dataset, licence, tuple(reference_pose))


def _sided(base: dict[str, str], left: dict[str, str], right: dict[str, str]) -> dict[str, str]:
    out = dict(base)
    out.update({f"left_{k}": v for k, v in left.items()})
    out.update({f"right_{k}": v for k, v in right.items()})
    return out


_BANDAI = _sided(
    {
        "pelvis": "Hips",
        "spine1": "Spine",
        "spine2": "Spine",
        "spine3": "Chest",
        "neck": "Neck",
        "head": "Head",
    },
    *(
        {
            "hip": f"UpperLeg_{s}",
            "knee": f"LowerLeg_{s}",
            "ankle": f"Foot_{s}",
            "foot": f"Toes_{s}",
            "collar": f"Shoulder_{s}",
            "shoulder": f"UpperArm_{s}",
            "elbow": f"LowerArm_{s}",
            "wrist": f"Hand_{s}",
        }  # fmt: skip
        for s in "LR"
    ),
)
_CMU = _sided(
    {
        "pelvis": "Hips",
        "spine1": "LowerBack",
        "spine2": "Spine",
        "spine3": "Spine1",
        "neck": "Neck1",
        "head": "Head",
    },
    *(
        {
            "hip": f"{s}UpLeg",
            "knee": f"{s}Leg",
            "ankle": f"{s}Foot",
            "foot": f"{s}ToeBase",
            "collar": f"{s}Shoulder",
            "shoulder": f"{s}Arm",
            "elbow": f"{s}ForeArm",
            "wrist": f"{s}Hand",
        }  # fmt: skip
        for s in ("Left", "Right")
    ),
)
_CMU_3DSMAX = _sided(
    {
        "pelvis": "Hips",
        "spine1": "lowerback",
        "spine2": "Chest",
        "spine3": "Chest2",
        "neck": "Neck",
        "head": "Head",
    },
    *(
        {
            "hip": f"{s}Hip",
            "knee": f"{s}Knee",
            "ankle": f"{s}Ankle",
            "foot": f"{s}Toe",
            "collar": f"{s}Collar",
            "shoulder": f"{s}Shoulder",
            "elbow": f"{s}Elbow",
            "wrist": f"{s}Wrist",
        }  # fmt: skip
        for s in ("Left", "Right")
    ),
)
_CMU_SCALE = 0.0254 / 0.45  # the ASF length unit: 1/0.45 inch, 0.05644 m

# Bandai's BVH rest pose has every bone along +x, so its map carries a neutral standing reference: each
# joint's chordal mean of the first-frame local rotations over the 50 "normal"-style clips of dataset 2
# (they all start standing, arms hanging; median spread 1.4-8.5 deg per joint). Hips: any heading will
# do (the calibration is invariant to the root rotation).
_BANDAI_REFERENCE = (
    ("Hips", (90.0, 0.0, 0.0)), ("Spine", (89.4, 85.5, -89.0)), ("Chest", (1.3, -0.1, 0.9)),
    ("Neck", (1.9, -1.8, 2.6)), ("Head", (5.4, -0.2, -3.9)),
    ("Shoulder_L", (-89.9, -0.3, -71.8)), ("UpperArm_L", (-67.3, 31.9, -15.6)),
    ("LowerArm_L", (4.0, 9.4, -29.8)), ("Hand_L", (5.2, 5.5, -6.1)),
    ("Shoulder_R", (88.0, 6.5, -72.3)), ("UpperArm_R", (-64.7, 34.4, -8.8)),
    ("LowerArm_R", (3.8, 9.6, -24.1)), ("Hand_R", (7.4, 5.3, -1.9)),
    ("UpperLeg_L", (-176.1, -9.0, -4.5)), ("LowerLeg_L", (0.0, 0.1, 20.8)),
    ("Foot_L", (-0.1, 2.7, -61.6)), ("Toes_L", (-0.1, -0.1, -19.5)),
    ("UpperLeg_R", (-179.3, 12.1, 172.1)), ("LowerLeg_R", (0.0, 0.1, 22.5)),
    ("Foot_R", (1.4, 3.0, -61.5)), ("Toes_R", (0.0, -0.1, -20.7)),
)  # fmt: skip

SKELETON_MAPS: dict[str, SkeletonMap] = {
    # Bandai has no joint between Spine and Chest: spine2 sits midway on that bone.
    "bandai": _map(
        "bandai", _BANDAI, 0.01, "bandai", BANDAI_LICENCE, {"spine2": ("Spine", "Chest")}, _BANDAI_REFERENCE
    ),
    # CMU's rest pose is a standing pose; its LowerBack sits on Hips (zero-length bone), so spine1 sits
    # midway between Hips and Spine.
    "cmu": _map("cmu", _CMU, _CMU_SCALE, "cmu", CMU_LICENCE, {"spine1": ("Hips", "Spine")}),
    "cmu_3dsmax": _map(
        "cmu_3dsmax", _CMU_3DSMAX, _CMU_SCALE, "cmu", CMU_LICENCE, {"spine1": ("Hips", "Chest")}
    ),
}


SKELETON_FAMILIES: dict[str, tuple[str, ...]] = {
    **{k: (k,) for k in SKELETON_MAPS},
    "cmu": ("cmu", "cmu_3dsmax"),  # CMU clips come with either naming (131_01 uses 3ds Max names)
}
"""Values accepted by ``skeleton_map``: each names the maps it may pick from."""


def detect_skeleton_map(data: BvhData, candidates: tuple[str, ...] | None = None) -> SkeletonMap:
    """The first map (of ``candidates``, default all) whose joint names all occur in the file.

    Raises :class:`MotionDataError` naming the file, the closest map and its missing joints otherwise.
    """
    names = set(data.skeleton.names)
    maps = [SKELETON_MAPS[k] for k in (candidates or tuple(SKELETON_MAPS))]
    for m in maps:
        if m.required_joints() <= names:
            return m
    closest = min(maps, key=lambda m: len(m.required_joints() - names))
    missing = sorted(closest.required_joints() - names)
    raise MotionDataError(
        f"{data.path}: unknown skeleton: no joint map fits (closest {closest.name!r} lacks {missing[:6]}"
        f"{' ...' if len(missing) > 6 else ''}); known maps: {', '.join(m.name for m in maps)}"
    )


# --- small batched rotation helpers (numpy, float64) -------------------------------------------------


def _normalise(v: np.ndarray, eps: float = 1e-12) -> np.ndarray:
    return v / np.maximum(np.linalg.norm(v, axis=-1, keepdims=True), eps)


def _frame(primary: np.ndarray, secondary: np.ndarray) -> np.ndarray:
    """Orthonormal frame (columns) [e1, e2, e1 x e2] with e1 = primary, e2 from secondary. [...,3] -> [...,3,3]"""
    e1 = _normalise(primary)
    e2 = _normalise(secondary - (secondary * e1).sum(-1, keepdims=True) * e1)
    return np.stack([e1, e2, np.cross(e1, e2)], -1)


def _minimal_rotation(u: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Smallest rotation taking direction u to direction w, [..., 3] -> [..., 3, 3] (u = -w: about any normal)."""
    u, w = _normalise(u), _normalise(w)
    axis = np.cross(u, w)
    c = (u * w).sum(-1)
    s = np.linalg.norm(axis, axis=-1)
    # antiparallel: rotate by pi about a normal of u
    fallback = np.cross(u, np.where(np.abs(u[..., :1]) < 0.9, [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]))
    axis = np.where((s < 1e-9)[..., None], fallback, axis)
    axis = _normalise(axis)
    angle = np.arctan2(s, c)
    K = np.zeros((*axis.shape[:-1], 3, 3))
    K[..., 0, 1], K[..., 0, 2], K[..., 1, 2] = -axis[..., 2], axis[..., 1], -axis[..., 0]
    K = K - np.swapaxes(K, -1, -2)
    return np.eye(3) + np.sin(angle)[..., None, None] * K + (1 - np.cos(angle))[..., None, None] * (K @ K)


# --- the retargeting ---------------------------------------------------------------------------------


@dataclass(frozen=True)
class _Source:
    rotations: np.ndarray  # [T, 22, 3, 3] global rotation of each SMPL joint's rotation source
    positions: np.ndarray  # [T, 22, 3] source position standing for each SMPL joint (metres)


def _gather(data: BvhData, smap: SkeletonMap, motion: np.ndarray | None = None) -> _Source:
    d = data if motion is None else BvhData(data.path, data.skeleton, motion, data.frame_time)
    R, p = bvh_forward_kinematics(d, smap.scale)
    idx = data.skeleton.index
    rot = R[:, [idx(n) for n in smap.rotation_source]]
    pos = np.stack([p[:, [idx(n) for n in names]].mean(1) for names in smap.position_source], 1)
    return _Source(rot, pos)


def _pelvis_offset(ref: _Source, skeleton: Skeleton) -> np.ndarray:
    """Constant offset c (source pelvis frame, metres) of the SMPL-shaped pelvis from the source pelvis.

    Source skeletons put their root anywhere near the hips (Bandai: 2 cm above the hip joints; SMPL:
    9 cm), so the pelvis->hip bones could not follow the source with any pelvis rotation. The SMPL pelvis
    is placed where SMPL's rest shape puts it relative to the source hip joints and spine, scaled by the
    hip width; it moves rigidly with the source pelvis: ``p_pelvis(t) = p_root(t) + S_0(t) c``.
    """
    rest = skeleton.rest_joints.numpy()
    pos = ref.positions[0]
    hip_mid, smpl_mid = pos[[1, 2]].mean(0), rest[[1, 2]].mean(0)
    lateral = _normalise(pos[1] - pos[2])
    frame_src = _frame(lateral, pos[3] - hip_mid)
    frame_smpl = _frame(rest[1] - rest[2], rest[3] - smpl_mid)
    scale = np.linalg.norm(pos[1] - pos[2]) / np.linalg.norm(rest[1] - rest[2])
    target = hip_mid + scale * frame_src @ frame_smpl.T @ (rest[0] - smpl_mid)
    return ref.rotations[0, 0].T @ (target - pos[0])


def _with_pelvis(src: _Source, offset: np.ndarray) -> _Source:
    pos = src.positions.copy()
    pos[:, 0] = pos[:, 0] + src.rotations[:, 0] @ offset
    return _Source(src.rotations, pos)


def _bones(positions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Source bone vectors [T, 22, 3] along each SMPL joint's primary child, and a validity mask [22]."""
    child = np.array([c if c is not None else j for j, c in enumerate(PRIMARY_CHILD)])
    vec = positions[:, child] - positions
    valid = np.linalg.norm(vec, axis=-1).min(0) > 1e-4  # zero-length bones fix no direction
    return vec, valid & np.array([c is not None for c in PRIMARY_CHILD])


def _reference_pose(src: _Source, skeleton: Skeleton, aligned: frozenset[int] = ALIGNED_JOINTS) -> np.ndarray:
    """Neutral SMPL global rotations [22, 3, 3] for a (single-frame) source reference pose.

    * pelvis: the frame of the hip line and the pelvis->neck chord, fitted to the source's;
    * torso, neck, head, wrists, feet (:data:`TRANSFER_JOINTS`, :data:`PRIMARY_CHILD` None): identity local
      rotation, so SMPL's own spine curvature and head carriage stand for the source's neutral ones;
    * limbs (:data:`ALIGNED_JOINTS`): the parent's frame turned by the minimal rotation that lays the SMPL
      rest bone onto the source bone (no twist about the bone relative to the parent).
    """
    rest = skeleton.rest_joints.numpy()
    pos = src.positions[0]
    G = np.zeros((NUM_JOINTS, 3, 3))
    G[0] = _frame(pos[1] - pos[2], pos[12] - pos[0]) @ _frame(rest[1] - rest[2], rest[12] - rest[0]).T
    vec, valid = _bones(src.positions[:1])
    for j in range(1, NUM_JOINTS):
        G[j] = G[PARENTS[j]]
        c = PRIMARY_CHILD[j]
        if j in aligned and valid[j]:
            G[j] = _minimal_rotation(G[j] @ (rest[c] - rest[j]), vec[0, j]) @ G[j]
    return G


_CALIBRATIONS: dict[tuple, tuple[np.ndarray, np.ndarray]] = {}  # per skeleton, not per clip


def calibrate(
    data: BvhData, smap: SkeletonMap, skeleton: Skeleton, torso: str = "natural"
) -> tuple[np.ndarray, np.ndarray]:
    """Per-skeleton calibration from the map's reference pose (it depends on the skeleton, not the clip).

    -> (rotations C_j [22, 3, 3] with ``G_j(ref) = S_j(ref) C_j`` for the neutral SMPL pose ``G(ref)`` of
    :func:`_reference_pose`, pelvis offset [3], see :func:`_pelvis_offset`). Cached on the source
    hierarchy, map, SMPL skeleton and ``torso`` (every clip of a dataset shares them).
    """
    sk = data.skeleton
    rest = skeleton.rest_joints.numpy()
    key = (smap, torso, sk.names, sk.parents, sk.offsets.tobytes(), rest.tobytes())
    if key in _CALIBRATIONS:
        C, offset = _CALIBRATIONS[key]
        return C.copy(), offset.copy()
    local = {}
    if smap.reference_pose:
        names, angles = zip(*smap.reference_pose, strict=True)
        R = so3.euler_to_matrix("ZXY", torch.tensor(angles, dtype=torch.float64), degrees=True).numpy()
        local = dict(zip(names, R, strict=True))
    R, p = bvh_pose_forward_kinematics(sk, local, smap.scale)
    idx = sk.index
    ref = _Source(
        R[None, [idx(n) for n in smap.rotation_source]],
        np.stack([p[[idx(n) for n in names]].mean(0) for names in smap.position_source])[None],
    )
    offset = _pelvis_offset(ref, skeleton)
    ref = _with_pelvis(ref, offset)
    G = _reference_pose(ref, skeleton, aligned_joints(torso))
    C = np.swapaxes(ref.rotations[0], -1, -2) @ G
    if len(_CALIBRATIONS) >= 64:
        _CALIBRATIONS.clear()
    _CALIBRATIONS[key] = (C, offset)
    return C.copy(), offset.copy()


def _sqrt_rotation(R: np.ndarray) -> np.ndarray:
    """The rotation halfway from identity to R (same axis, half the angle). [..., 3, 3]"""
    q = so3.matrix_to_quaternion(torch.from_numpy(R)).numpy()  # (x, y, z, w)
    q = q * np.where(q[..., 3:] < 0, -1.0, 1.0)  # shortest arc
    q[..., 3] += 1.0
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    return so3.quaternion_to_matrix(torch.from_numpy(q)).numpy()


def retarget_global_rotations(
    source_rotations: np.ndarray,
    source_positions: np.ndarray,
    calibration: np.ndarray,
    skeleton: Skeleton | None = None,
    rotation_source: tuple[str, ...] | None = None,
    torso: str = "natural",
) -> np.ndarray:
    """SMPL global rotations from source rotations and positions (module docstring, steps 2-3).

    source_rotations: shape=[T, 22, 3, 3] (global rotation of each SMPL joint's source joint);
    source_positions: shape=[T, 22, 3]; calibration: shape=[22, 3, 3] -> shape=[T, 22, 3, 3]
    rotation_source: the map's source joint names; a joint driven by the same source joint as its
    primary child (Bandai's spine1 and spine2) takes half of the calibrated rotation from its parent.
    """
    skeleton = skeleton or Skeleton.smpl_mean()
    rest = skeleton.rest_joints.numpy()
    aligned = aligned_joints(torso)
    vec, valid = _bones(source_positions)
    G = source_rotations @ calibration  # calibrated rotation transfer, G_j = S_j C_j
    for j in range(1, NUM_JOINTS):
        c, p = PRIMARY_CHILD[j], PARENTS[j]
        if (
            torso == "natural"
            and rotation_source is not None
            and c is not None
            and rotation_source[j] == rotation_source[c]
            and rotation_source[j] != rotation_source[p]
        ):
            G[:, j] = G[:, p] @ _sqrt_rotation(np.swapaxes(G[:, p], -1, -2) @ G[:, c])
        elif j in aligned and valid[j]:
            G[:, j] = _minimal_rotation(G[:, j] @ (rest[c] - rest[j]), vec[:, j]) @ G[:, j]
    return G


def bone_direction_errors(
    sequence: MotionSequence, source_positions: np.ndarray, degrees: bool = True
) -> tuple[np.ndarray, np.ndarray]:
    """Angle between every retargeted SMPL bone and the source bone it follows.

    Bones: each SMPL parent->child pair whose two joints have distinct source positions.
    source_positions: shape=[T, 22, 3] -> (angles shape=[T, B], child joint index of each bone shape=[B])
    """
    joints = sequence.joint_positions().double().numpy()
    children = [c for c in range(1, NUM_JOINTS)]
    par = [PARENTS[c] for c in children]
    src = source_positions[:, children] - source_positions[:, par]
    keep = np.linalg.norm(src, axis=-1).min(0) > 1e-4
    children = np.array(children)[keep]
    par = np.array(par)[keep]
    src = _normalise(src[:, keep])
    out = _normalise(joints[:, children] - joints[:, par])
    ang = np.arccos(np.clip((src * out).sum(-1), -1.0, 1.0))
    return (np.degrees(ang) if degrees else ang), children


def retarget_bvh(
    data: BvhData,
    skeleton_map: str | SkeletonMap = "auto",
    skeleton: Skeleton | None = None,
    return_source: bool = False,
    torso: str = "natural",
):
    """A parsed BVH as a :class:`MotionSequence` on SMPL-22 (see the module docstring).

    skeleton_map: ``"auto"``, a key of :data:`SKELETON_MAPS` or a :class:`SkeletonMap`.
    return_source: also return the source positions [T, 22, 3] (metres) the bones were fitted to.
    torso: ``"natural"`` (default: natural SMPL spine, neck and collar rotations) or ``"follow"`` (every
        chain bone along the rig's), see :func:`aligned_joints`.
    """
    if torso not in TORSO_MODES:
        raise MotionDataError(f"{data.path}: torso must be one of {TORSO_MODES}, got {torso!r}")
    skeleton = skeleton or Skeleton.smpl_mean()
    if isinstance(skeleton_map, SkeletonMap):
        smap = skeleton_map
        missing = sorted(smap.required_joints() - set(data.skeleton.names))
        if missing:
            raise MotionDataError(
                f"{data.path}: the skeleton map {smap.name!r} does not fit: the file lacks the joints "
                f"{missing[:6]}{' ...' if len(missing) > 6 else ''}"
            )
    elif skeleton_map == "auto":
        smap = detect_skeleton_map(data)
    elif skeleton_map in SKELETON_FAMILIES:
        smap = detect_skeleton_map(data, SKELETON_FAMILIES[skeleton_map])
    else:
        raise MotionDataError(
            f"{data.path}: unknown skeleton_map {skeleton_map!r}; use 'auto' or one of {', '.join(SKELETON_FAMILIES)}"
        )
    C, offset = calibrate(data, smap, skeleton, torso)
    src = _with_pelvis(_gather(data, smap), offset)
    G = retarget_global_rotations(src.rotations, src.positions, C, skeleton, smap.rotation_source, torso)
    local = global_to_local_rotations(torch.from_numpy(G), skeleton).float()
    seq = MotionSequence(
        name=_stem(data.path),
        local_rotations=local.contiguous(),
        root_position=torch.from_numpy(src.positions[:, 0]).float(),
        fps=data.fps,
        provenance=Provenance(
            source=data.path, dataset=smap.dataset, licence=smap.licence, source_fps=data.fps
        ),
        skeleton=skeleton,
    )
    return (seq, src.positions) if return_source else seq


def _stem(path: str) -> str:
    name = path.replace("\\", "/").rsplit("/", 1)[-1]
    return name[:-4] if name.lower().endswith(".bvh") else name
