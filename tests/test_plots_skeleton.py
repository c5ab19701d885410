"""Stick figures and animations build and render (Agg backend)."""

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402
from matplotlib.animation import FuncAnimation  # noqa: E402

from hmdlib.data.synthetic import generate_sequence  # noqa: E402
from hmdlib.plots.skeleton import VIEWS, animate_skeletons, plot_skeleton, plot_skeletons  # noqa: E402


@pytest.fixture(scope="module")
def positions() -> np.ndarray:
    return generate_sequence(1.0, 0, activities=["walk"]).joint_positions().numpy()


@pytest.mark.parametrize("view", VIEWS)
def test_plot_skeleton_draws_21_bones(positions, view):
    fig = plt.figure()
    ax = fig.add_subplot(projection="3d" if view == "3d" else None)
    lines, sc = plot_skeleton(ax, positions[0], view=view, joint_colors=np.arange(22.0))
    assert len(lines) == 21
    if view == "side":  # screen x = world Z, screen y = world Y
        np.testing.assert_allclose(lines[0].get_xydata()[:, 1], positions[0, [0, 1], 1])
    fig.canvas.draw()
    plt.close(fig)


def test_plot_skeletons_side_by_side(positions):
    fig, axes = plot_skeletons([positions[0], positions[10]], titles=["a", "b"], view="front", colors="k")
    assert len(axes) == 2 and axes[1].get_title() == "b"
    plt.close(fig)


def test_animation_builds_and_renders_frames(positions):
    errors = np.abs(np.random.default_rng(0).normal(size=(6, 22)))
    anim = animate_skeletons([positions[:6], positions[:6] + 0.01], titles=["truth", "pred"],
                             joint_colors=[errors, errors], fps=30)  # fmt: skip
    assert isinstance(anim, FuncAnimation)
    html = anim.to_jshtml()
    assert "<script" in html and "animation" in html.lower()


def test_bad_shapes_raise(positions):
    fig, ax = plt.subplots()
    with pytest.raises(ValueError, match="22, 3"):
        plot_skeleton(ax, positions[0, :10])
    with pytest.raises(ValueError, match="same length"):
        animate_skeletons([positions[:5], positions[:4]])
    with pytest.raises(ValueError, match="view"):
        plot_skeleton(ax, positions[0], view="oblique")
    plt.close(fig)
