"""Throughput of batched FK and SO(3) log against naive references, measured in one run.

    .venv/bin/python benchmarks/bench_geometry.py [--threads 2] [--repeats 5] [--round-time 0.03]

FK: :func:`hmdlib.skeleton.forward_kinematics` (the package's one FK, :class:`~hmdlib.skeleton.LevelKinematics`:
one 3x4 product per depth level) against :func:`forward_kinematics_naive` (one 4x4 product per joint) and
against the joint-by-joint rotation/translation walk that was the skeleton's FK until the two were merged
(rebuilt here for the comparison, forward and forward + backward). SO(3) log: :func:`hmdlib.geometry.so3.log` against a per-element Python loop over scipy's
``Rotation.from_matrix(R).as_rotvec()``. float32 inputs, CPU. Each figure is the median over repeated
rounds of ``torch.utils.benchmark.Timer.timeit``, the candidates interleaved round by round. Also the
loss primitives with their previous implementations as references: :func:`so3.squared_geodesic_angle`
(trace and skew part) against ``|log(A^T B)|^2`` through the quaternion, :func:`so3.rotation_6d_to_matrix`
(written out) against :func:`roma.special_gramschmidt`, forward + backward, at 22 joints x batch. Total
run time is about 30-40 s.
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics

import roma
import torch
from scipy.spatial.transform import Rotation
from torch.utils import benchmark

from hmdlib.geometry import se3, so3
from hmdlib.skeleton import Skeleton, forward_kinematics, forward_kinematics_naive

BATCH_SIZES = (1, 256, 4096)


def forward_kinematics_per_joint(
    local_rotations: torch.Tensor, root_position: torch.Tensor, skeleton: Skeleton | None = None
) -> torch.Tensor:
    """The previous skeleton FK: ``R_j = R_p Omega_j``, ``t_j = t_p + R_p o_j`` joint by joint on [..., 3, 3]
    slices, the 4x4 matrices built once at the end (also the reference of benchmarks/bench_models.py)."""
    skeleton = skeleton or Skeleton.smpl_mean()
    offsets = skeleton.offsets.to(local_rotations)
    rotations: list[torch.Tensor] = []
    translations: list[torch.Tensor] = []
    for j, p in enumerate(skeleton.parents):
        omega = local_rotations[..., j, :, :]
        if p < 0:
            rotations.append(omega)
            translations.append(root_position.to(offsets.dtype).expand(*local_rotations.shape[:-3], 3))
        else:
            R_p = rotations[p]
            rotations.append(R_p @ omega)
            translations.append(translations[p] + R_p @ offsets[j])
    return se3.from_rotation_translation(torch.stack(rotations, -3), torch.stack(translations, -2))


def log_naive(R: torch.Tensor) -> torch.Tensor:
    """One rotation at a time through scipy (the per-element reference)."""
    return torch.stack([torch.as_tensor(Rotation.from_matrix(r).as_rotvec()) for r in R.double().numpy()])


def _interleaved_medians(fns, args, threads: int, repeats: int, round_time: float) -> list[float]:
    """Median seconds per call of each function, timed in interleaved rounds.

    Alternating the candidates round by round keeps a change in machine load from favouring one of them.
    """
    timers = [benchmark.Timer("fn(*args)", globals={"fn": f, "args": args}, num_threads=threads) for f in fns]
    numbers = []
    for t in timers:  # calls per round so that one round takes about round_time
        once = t.timeit(1).median
        numbers.append(max(1, int(round_time / max(once, 1e-7))))
    samples: list[list[float]] = [[] for _ in fns]
    for _ in range(repeats):
        for k, t in enumerate(timers):
            samples[k].append(t.timeit(numbers[k]).median)
    return [statistics.median(x) for x in samples]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--repeats", type=int, default=5, help="interleaved timing rounds per cell")
    parser.add_argument("--round-time", type=float, default=0.03, help="seconds per round and function")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    gen = torch.Generator().manual_seed(0)
    print(
        f"torch {torch.__version__}, {platform.machine()}, {args.threads} threads, float32, "
        f"load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} CPUs; medians of {args.repeats} rounds"
    )
    print(f"{'what':<36}{'batch':>6}{'hmdlib /s':>12}{'reference /s':>14}{'ratio':>7}")

    def row(what, B, t_lib, t_ref):
        print(f"{what:<36}{B:>6}{B / t_lib:>12.3g}{B / t_ref:>14.3g}{t_ref / t_lib:>7.1f}")

    timing = dict(threads=args.threads, repeats=args.repeats, round_time=args.round_time)
    for B in BATCH_SIZES:
        R = so3.exp(torch.randn(B, 22, 3, generator=gen))
        root = torch.randn(B, 3, generator=gen)
        ref = forward_kinematics_naive(R, root)
        torch.testing.assert_close(forward_kinematics(R, root), ref, atol=1e-5, rtol=0)
        torch.testing.assert_close(forward_kinematics_per_joint(R, root), ref, atol=1e-5, rtol=0)
        fns = [forward_kinematics, forward_kinematics_naive, forward_kinematics_per_joint]
        t_lib, t_naive, t_joint = _interleaved_medians(fns, (R, root), **timing)
        row("FK poses vs naive (4x4 per joint)", B, t_lib, t_naive)
        row("FK poses vs per joint (previous)", B, t_lib, t_joint)
    for B in BATCH_SIZES:
        Rs = so3.exp(torch.randn(B, 3, generator=gen))
        torch.testing.assert_close(so3.log(Rs).double(), log_naive(Rs), atol=1e-5, rtol=0)
        t_lib, t_ref = _interleaved_medians([so3.log, log_naive], (Rs,), **timing)
        row("SO(3) log vs scipy loop", B, t_lib, t_ref)

    def backward_of(fn):
        def run(*args):
            args = [a.detach().requires_grad_() for a in args]
            out = fn(*args)
            out.backward(torch.ones_like(out))

        return run

    def sq_angle_previous(A, B):
        phi = so3.log(A.transpose(-1, -2) @ B)
        return (phi * phi).sum(-1)

    def gs_previous(x):
        return roma.special_gramschmidt(torch.stack([x[..., :3], x[..., 3:]], -1))

    for B in (256, 4096):
        A, Bm = so3.uniform((B, 22), generator=gen), so3.uniform((B, 22), generator=gen)
        fns = [backward_of(so3.squared_geodesic_angle), backward_of(sq_angle_previous)]
        t_lib, t_ref = _interleaved_medians(fns, (A, Bm), **timing)
        row("theta^2 fwd+bwd vs quaternion log", B, t_lib, t_ref)
        x = torch.randn(B, 22, 6, generator=gen)
        fns = [backward_of(so3.rotation_6d_to_matrix), backward_of(gs_previous)]
        t_lib, t_ref = _interleaved_medians(fns, (x,), **timing)
        row("6D -> R fwd+bwd vs roma", B, t_lib, t_ref)
        R = so3.exp(torch.randn(B, 22, 3, generator=gen))
        root = torch.randn(B, 3, generator=gen)
        fns = [backward_of(forward_kinematics), backward_of(forward_kinematics_per_joint)]
        t_lib, t_ref = _interleaved_medians(fns, (R, root), **timing)
        row("FK fwd+bwd vs per joint (previous)", B, t_lib, t_ref)


if __name__ == "__main__":
    main()
