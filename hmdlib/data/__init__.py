"""Motion data: the in-memory sequence type, the sources, and the paper's preprocessing into windows.

    sources (synthetic, AMASS, BVH) -> MotionSequence -> preprocess (30 Hz, split, canonical frame)
    -> MotionWindows (train/validation L = 16, test L_test = 64, stride 4) -> WindowBatch

``prepare_synthetic`` / ``prepare_real`` return a :class:`PreparedData`, cached on disk (``$HMD_CACHE_DIR``
or ``~/.cache/hmdlib``). The importers and the generator live in their own modules
(``hmdlib.data.synthetic``, ``hmdlib.data.bvh``, ``hmdlib.data.amass``) and are imported on use.
"""

from hmdlib.data.cache import default_cache_dir
from hmdlib.data.datasets import (
    PreparedData,
    discover_sources,
    load_source,
    prepare_real,
    prepare_sequences,
    prepare_synthetic,
)
from hmdlib.data.motion import MotionSequence, Provenance
from hmdlib.data.preprocess import (
    FRAMES,
    STRIDE,
    TARGET_FPS,
    TEST_LENGTH,
    TRAIN_LENGTH,
    canonical_transforms,
    downsample,
    downsample_factor,
    num_windows,
    split_sequences,
)
from hmdlib.data.windows import MotionWindows, WindowBatch

__all__ = [
    "MotionSequence",
    "Provenance",
    "MotionWindows",
    "WindowBatch",
    "PreparedData",
    "prepare_sequences",
    "prepare_synthetic",
    "prepare_real",
    "discover_sources",
    "load_source",
    "default_cache_dir",
    "FRAMES",
    "STRIDE",
    "TARGET_FPS",
    "TEST_LENGTH",
    "TRAIN_LENGTH",
    "canonical_transforms",
    "downsample",
    "downsample_factor",
    "num_windows",
    "split_sequences",
]
