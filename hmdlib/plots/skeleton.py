"""Stick figures of the SMPL-22 skeleton: still plots and animations that play inline in JupyterLab.

Positions are in hmdlib's world frame (Y up, metres). A 2D ``view`` projects onto two world axes:
``"front"`` faces the body from +Z (screen x = world X, so the body's left is on the viewer's right),
``"side"`` looks along -X from the body's left (screen x = Z, forward to the right), ``"top"`` looks down
-Y (screen x = X, screen y = Z).
``view="3d"`` draws on an ``Axes3D`` with world Y shown as the vertical axis.

In notebooks::

    anim = animate_skeletons([seq.joint_positions().numpy()], titles=["synthetic"], fps=30)
    IPython.display.HTML(anim.to_jshtml())
"""

from __future__ import annotations

from collections.abc import Sequence

import matplotlib.pyplot as plt
import numpy as np
from matplotlib import animation, cm
from matplotlib import colors as mcolors

from hmdlib.skeleton import PARENTS

__all__ = ["VIEWS", "bone_colors", "plot_skeleton", "plot_skeletons", "animate_skeletons"]

VIEWS = ("front", "side", "top", "3d")

_LEFT = {1, 4, 7, 10, 13, 16, 18, 20}
_RIGHT = {2, 5, 8, 11, 14, 17, 19, 21}
_SIDE_COLORS = {"left": "tab:blue", "right": "tab:red", "center": "0.25"}


def bone_colors() -> list[str]:
    """Default colour per bone (indexed by child joint 1..21): left blue, right red, spine grey."""
    return [
        _SIDE_COLORS["left"]
        if j in _LEFT
        else _SIDE_COLORS["right"]
        if j in _RIGHT
        else _SIDE_COLORS["center"]
        for j in range(len(PARENTS))
    ]


def _project(p: np.ndarray, view: str) -> np.ndarray:
    """[..., 3] world -> [..., 2] screen (or [..., 3] for 3d as (X, Z, Y))."""
    if view == "front":
        return np.stack([p[..., 0], p[..., 1]], -1)
    if view == "side":
        return np.stack([p[..., 2], p[..., 1]], -1)
    if view == "top":
        return np.stack([p[..., 0], p[..., 2]], -1)
    if view == "3d":
        return np.stack([p[..., 0], p[..., 2], p[..., 1]], -1)
    raise ValueError(f"view must be one of {VIEWS}, got {view!r}")


def _check_positions(x: np.ndarray, what: str, ndim: int) -> np.ndarray:
    x = np.asarray(x, dtype=np.float64)
    if x.ndim != ndim or x.shape[-2:] != (len(PARENTS), 3):
        shape = "(22, 3)" if ndim == 2 else "(T, 22, 3)"
        raise ValueError(f"{what} must have shape {shape}, got {x.shape}")
    return x


def _joint_rgba(values: np.ndarray | None, cmap, norm) -> np.ndarray | None:
    if values is None:
        return None
    return cmap(norm(np.asarray(values, dtype=np.float64)))


def plot_skeleton(
    ax,
    joint_positions,
    colors=None,
    *,
    view: str = "side",
    joint_colors=None,
    cmap="viridis",
    vmin: float | None = None,
    vmax: float | None = None,
    linewidth: float = 2.5,
    joint_size: float = 12.0,
    floor: bool = True,
    center: bool = True,
    extent: float = 1.1,
    alpha: float = 1.0,
):
    """Draw one stick figure on ``ax`` and return the created artists (bone lines, joint scatter).

    joint_positions: shape=[22, 3] metres, world frame (Y up)
    colors: one colour for all bones, or a list of 22 (bone j joins j and its parent; entry 0 unused);
        default: left side blue, right side red, spine grey
    view: "front" | "side" | "top" | "3d" (``ax`` must then be a 3D axes)
    joint_colors: shape=[22] values (e.g. per-joint errors) mapped through ``cmap`` onto the joint markers
    center: centre the axes on the pelvis (horizontally) with half-width ``extent`` metres
    """
    x = _check_positions(joint_positions, "joint_positions", 2)
    q = _project(x, view)
    if colors is None:
        colors = bone_colors()
    elif isinstance(colors, str) or (
        np.ndim(colors) == 1 and len(colors) in (3, 4) and not isinstance(colors[0], str)
    ):
        colors = [colors] * len(PARENTS)
    cmap = plt.get_cmap(cmap)
    norm = mcolors.Normalize(
        vmin=vmin if vmin is not None else (np.min(joint_colors) if joint_colors is not None else 0.0),
        vmax=vmax if vmax is not None else (np.max(joint_colors) if joint_colors is not None else 1.0),
    )
    rgba = _joint_rgba(joint_colors, cmap, norm)
    lines = []
    for j, p in enumerate(PARENTS):
        if p < 0:
            continue
        seg = q[[p, j]].T
        (ln,) = ax.plot(*seg, color=colors[j], lw=linewidth, alpha=alpha, solid_capstyle="round")
        lines.append(ln)
    if view == "3d":
        sc = ax.scatter(
            *q.T, s=joint_size, c=rgba if rgba is not None else "k", alpha=alpha, depthshade=False
        )
        if center:
            cx, cz = x[0, 0], x[0, 2]
            ax.set_xlim(cx - extent, cx + extent)
            ax.set_ylim(cz - extent, cz + extent)
            ax.set_zlim(0, 2 * extent)
        ax.set_xlabel("X (left)")
        ax.set_ylabel("Z (forward)")
        ax.set_zlabel("Y (up)")
        if floor and center:
            g = np.linspace(-extent, extent, 2)
            gx, gz = np.meshgrid(cx + g, cz + g)
            ax.plot_surface(gx, gz, np.zeros_like(gx), color="0.85", alpha=0.3, zorder=-1)
    else:
        sc = ax.scatter(*q.T, s=joint_size, c=rgba if rgba is not None else "k", zorder=3, alpha=alpha)
        ax.set_aspect("equal")
        if center:
            c0 = q[0]
            if view == "top":
                ax.set_xlim(c0[0] - extent, c0[0] + extent)
                ax.set_ylim(c0[1] - extent, c0[1] + extent)
            else:
                ax.set_xlim(c0[0] - extent, c0[0] + extent)
                ax.set_ylim(-0.05, 2 * extent - 0.05)
        if floor and view != "top":
            ax.axhline(0.0, color="0.6", lw=1, zorder=0)
    return lines, sc


def plot_skeletons(
    poses: Sequence,
    titles: Sequence[str] | None = None,
    *,
    view: str = "side",
    figsize_per: tuple[float, float] = (2.6, 3.2),
    **kwargs,
):
    """Side-by-side stick figures; poses: list of arrays of shape [22, 3]. Returns (fig, axes)."""
    n = len(poses)
    if n == 0:
        raise ValueError("poses must contain at least one pose")
    proj = {"projection": "3d"} if view == "3d" else {}
    fig, axes = plt.subplots(
        1, n, figsize=(figsize_per[0] * n, figsize_per[1]), subplot_kw=proj, squeeze=False
    )
    for i, (ax, x) in enumerate(zip(axes[0], poses, strict=True)):
        plot_skeleton(ax, x, view=view, **kwargs)
        if titles is not None:
            ax.set_title(titles[i], fontsize=9)
        if view != "3d":
            ax.set_xticks([])
            ax.set_yticks([])
    fig.tight_layout()
    return fig, list(axes[0])


def animate_skeletons(
    sequences: Sequence,
    titles: Sequence[str] | None = None,
    joint_colors: Sequence | None = None,
    fps: float = 30.0,
    *,
    view: str = "side",
    follow: bool = True,
    extent: float = 1.1,
    cmap="viridis",
    vmin: float | None = None,
    vmax: float | None = None,
    step: int = 1,
    figsize_per: tuple[float, float] = (2.8, 3.4),
) -> animation.FuncAnimation:
    """Animate sequences side by side (same length T) as stick figures.

    sequences: list of arrays of shape [T, 22, 3] (metres, world frame)
    titles: one per sequence
    joint_colors: None or a list (one per sequence) of arrays [T, 22] (e.g. per-joint errors) shown with
        ``cmap`` on a shared ``vmin``/``vmax`` scale (default: the range over all of them); a colour bar is drawn
    fps: playback frame rate; ``step`` plays every step-th frame (at ``fps / step``)
    follow: keep the pelvis centred horizontally (else the axes cover the whole trajectory)
    -> matplotlib.animation.FuncAnimation; in JupyterLab: ``IPython.display.HTML(anim.to_jshtml())``
    """
    seqs = [_check_positions(s, f"sequences[{i}]", 3) for i, s in enumerate(sequences)]
    if not seqs:
        raise ValueError("sequences must contain at least one [T, 22, 3] array")
    T = seqs[0].shape[0]
    if any(s.shape[0] != T for s in seqs):
        raise ValueError(f"all sequences must have the same length, got {[s.shape[0] for s in seqs]}")
    if joint_colors is not None:
        joint_colors = [np.asarray(c, dtype=np.float64) for c in joint_colors]
        if len(joint_colors) != len(seqs) or any(c.shape != (T, len(PARENTS)) for c in joint_colors):
            raise ValueError(f"joint_colors must be one [T, 22] array per sequence (T = {T})")
        lo = vmin if vmin is not None else min(float(c.min()) for c in joint_colors)
        hi = vmax if vmax is not None else max(float(c.max()) for c in joint_colors)
        vmin, vmax = lo, hi if hi > lo else lo + 1e-9
    n = len(seqs)
    proj = {"projection": "3d"} if view == "3d" else {}
    fig, axes = plt.subplots(
        1, n, figsize=(figsize_per[0] * n, figsize_per[1]), subplot_kw=proj, squeeze=False
    )
    axes = list(axes[0])
    frames = list(range(0, T, max(int(step), 1)))

    def draw(k: int):
        artists = []
        for i, ax in enumerate(axes):
            ax.cla()
            x = seqs[i][frames[k]]
            jc = None if joint_colors is None else joint_colors[i][frames[k]]
            lines, sc = plot_skeleton(
                ax,
                x,
                view=view,
                joint_colors=jc,
                cmap=cmap,
                vmin=vmin,
                vmax=vmax,
                center=follow,
                extent=extent,
            )
            if not follow and view != "3d":
                q = _project(seqs[i], view)
                ax.set_xlim(q[..., 0].min() - 0.2, q[..., 0].max() + 0.2)
                ax.set_ylim(q[..., 1].min() - 0.2 if view == "top" else -0.05, q[..., 1].max() + 0.2)
            if titles is not None:
                ax.set_title(titles[i], fontsize=9)
            if view != "3d":
                ax.set_xticks([])
                ax.set_yticks([])
            artists += [*lines, sc]
        return artists

    draw(0)
    if joint_colors is not None:
        sm = cm.ScalarMappable(norm=mcolors.Normalize(vmin, vmax), cmap=plt.get_cmap(cmap))
        fig.colorbar(sm, ax=axes, shrink=0.7)
    else:
        fig.tight_layout()
    anim = animation.FuncAnimation(
        fig, draw, frames=len(frames), interval=1000.0 * max(int(step), 1) / fps, blit=False
    )
    plt.close(fig)  # the notebook shows the animation's HTML, not a stray still figure
    return anim
