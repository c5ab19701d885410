"""The streaming step as an ONNX graph for a game engine: :func:`export_streaming_onnx`, and
:class:`OnnxStreamingPredictor`, which runs it with onnxruntime behind :class:`StreamingPredictor`'s API.

The graph is the per-step map of ``StreamingPredictor(model, jit=True, canonicalize=...)``: the packed core
(encoder mean, decoder, forward kinematics; :class:`~hmdlib.models.streaming._PackedCore`) with the state
passed in and out, so the engine owns it and nothing is hidden in the runtime:

======================  ===================  ==================================================================
name                    shape (float32)      meaning
======================  ===================  ==================================================================
``head_and_hands``      [3, 4, 4]            the newest head, left wrist, right wrist poses (input)
``history``             [T, 3, 4, 4]         sequence models only (input): the previous step's window,
                                             oldest first; **all zeros starts a stream** (the first frame
                                             then fills the window, the padding of :func:`predict`)
``valid``               [3]                  models with ``input_mask`` only (input): 1 for a tracked joint,
                                             0 for a lost one (its pose is then not read; it enters the
                                             history as an all-zero pose); the head must be tracked
``body``                [22, 4, 4]           the SMPL-22 global poses of the posterior mean (output)
``next_history``        [T, 3, 4, 4]         sequence models only (output): feed it back as ``history``
======================  ===================  ==================================================================

T is the encoder's history (16). Per-frame models (settings 1, 3) have no state: ``head_and_hands`` ->
``body``. With ``canonicalize="headset"`` poses are in world coordinates in and out, and the canonical frame
of the newest head pose (:func:`hmdlib.data.preprocess.canonical_transform_from_reference`: heading from the
head's +Z axis on the ground, +Y when +Z is vertical, no heading for a zero rotation) is computed inside the
graph, so an engine needs no host code; the history is kept in world coordinates. Without it the poses are
in the model's frame, as for ``StreamingPredictor(canonicalize=None)``.

The graph does not validate its input (an engine would check in its own code): :class:`OnnxStreamingPredictor`
runs the same checks as :class:`StreamingPredictor` (its ``_check_frame``) before anything runs, and a
rejected frame leaves the history unchanged.

Exporter: by default the TorchScript-based ``torch.onnx.export(..., dynamo=False)``, opset 17. The packed
core is straight-line tensor code at fixed shapes, which tracing captures exactly, in about a second, with
no package beyond onnx. ``export_streaming_onnx(..., dynamo=True)`` uses the dynamo exporter (torch.export +
onnxscript, opset 18; 5-25 s, its progress output swallowed) for the same module; tested to the same
tolerances, and within noise as fast in onnxruntime (docs/models.md#onnx-export). torch 2.13 marks the
TorchScript exporter deprecated: should a later torch drop it, ``dynamo=True`` is the way on. Two parts of the TorchScript core
are rewritten for ONNX: the kernel-3 convolutions' ``as_strided`` im2col view (ONNX has no strided view) is
one row gather, and the canonical frame, computed on the host from six scalars by StreamingPredictor, is a
few graph operators (:func:`_canonical_frame_graph`).
"""

from __future__ import annotations

import contextlib
import copy
import io
import json
import logging
import os
import warnings
from pathlib import Path

import torch

from hmdlib.atomic_write import atomic_write_bytes
from hmdlib.errors import ConfigError
from hmdlib.geometry import se3
from hmdlib.models.streaming import (
    _check_frame,
    _check_valid,
    _HandHold,
    _lost_joints_filled,
    _PackedCore,
    _PackedSequenceEncoder,
    _window_blocks,
)
from hmdlib.models.vae import HmdVAE

Tensor = torch.Tensor

__all__ = ["OPSET", "DYNAMO_OPSET", "export_streaming_onnx", "OnnxStreamingPredictor"]

OPSET = 17
"""The ONNX opset of the exported graph (LayerNormalization needs 17)."""

DYNAMO_OPSET = 18
"""The lowest opset of the dynamo exporter's graph (its Split has no adapter down to 17)."""

_META_KEY = "hmdlib.streaming"


class _GatherIm2colEncoder(_PackedSequenceEncoder):
    """:class:`_PackedSequenceEncoder` with its im2col as one row gather of the padded map (rows t, t+1,
    t+2 for output t, tap-major as the packed weights) instead of an ``as_strided`` view, which ONNX cannot
    express (three slices and a concat measured 9 % slower in onnxruntime)."""

    def _conv(self, h: Tensor, w: Tensor, b: Tensor) -> Tensor:
        padded = torch.cat([self.zero_row, h, self.zero_row])
        cols = padded.index_select(0, self.im2col_rows).reshape(self.T, 3 * self.C)  # [T, 3C]
        return torch.addmm(b, cols, w)


def _frame_matrix() -> Tensor:
    """[32, 9]: the entries of C and C^-1 (row-major) as linear maps of ``q = (s, c, s o_x, s o_z, c o_x,
    c o_z, 1, o_x, o_z)``, with ``C = R_y(-psi) T(-o)``, ``C^-1 = T(o) R_y(psi)``, ``(s, c) = (sin psi, cos psi)``."""
    q = {"s": 0, "c": 1, "s*ox": 2, "s*oz": 3, "c*ox": 4, "c*oz": 5, "1": 6, "ox": 7, "oz": 8}
    C = {0: {"c": 1}, 2: {"s": -1}, 3: {"s*oz": 1, "c*ox": -1}, 5: {"1": 1}, 8: {"s": 1}, 10: {"c": 1},
         11: {"s*ox": -1, "c*oz": -1}, 15: {"1": 1}}  # fmt: skip
    C_inv = {0: {"c": 1}, 2: {"s": 1}, 3: {"ox": 1}, 5: {"1": 1}, 8: {"s": -1}, 10: {"c": 1}, 11: {"oz": 1},
             15: {"1": 1}}  # fmt: skip
    M = torch.zeros(32, 9)
    for offset, entries in ((0, C), (16, C_inv)):
        for i, terms in entries.items():
            for name, value in terms.items():
                M[offset + i, q[name]] = value
    return M


def _canonical_frame_graph(head: Tensor, matrix: Tensor, one: Tensor) -> tuple[Tensor, Tensor]:
    """``canonical_transform_from_reference(head)`` and its inverse as tensor operators: head [4, 4] ->
    (C, C^-1) [4, 4]; the same rule as ``hmdlib.models.streaming._canonical_frame_from_rows`` (heading from
    the head's +Z axis on the ground, its +Y axis when +Z is vertical, none for a zero rotation): one
    product of :func:`_frame_matrix` with ``q``, a few operators instead of 32 scalars stacked."""
    forward, up = head[[0, 2], 2], head[[0, 2], 1]  # (x, z) of the head's +Z and +Y axes
    f = torch.where((forward * forward).sum() >= 1e-6, forward, up)
    n = torch.sqrt((f * f).sum())
    sc = torch.where(n > 0, f / n.clamp_min(1e-30), torch.tensor([0.0, 1.0]))  # (sin psi, cos psi)
    o = head[[0, 2], 3]  # (o_x, o_z)
    q = torch.cat([sc, (sc[:, None] * o[None]).reshape(4), one, o])
    entries = (matrix @ q).reshape(2, 4, 4)
    return entries[0], entries[1]


class _OnnxStep(torch.nn.Module):
    """One streaming step with explicit state: (head_and_hands [3, 4, 4], history [T, 3, 4, 4]) ->
    (body [22, 4, 4], next_history [T, 3, 4, 4]); per-frame models: head_and_hands -> body."""

    def __init__(self, model: HmdVAE, canonicalize: bool):
        super().__init__()
        core = _PackedCore(model)
        if isinstance(core.encoder, _PackedSequenceEncoder):
            core.encoder.__class__ = _GatherIm2colEncoder  # the same buffers, an ONNX-expressible im2col
            T = core.encoder.T
            rows = (torch.arange(T)[:, None] + torch.arange(3)).reshape(-1)
            core.encoder.register_buffer("im2col_rows", rows, persistent=False)
        self.core = core
        self.register_buffer("frame_matrix", _frame_matrix(), persistent=False)
        self.register_buffer("one", torch.ones(1), persistent=False)
        self.canonicalize = canonicalize
        self.sequence = model.is_sequence_model
        self.masked = model.input_mask

    def forward(self, head_and_hands: Tensor, *state: Tensor):
        # state: (valid,) for a masked model, then (history,) for a sequence model
        if self.masked:
            valid, state = state[0], state[1:]
            head_and_hands = torch.where(valid[:, None, None] > 0.5, head_and_hands, torch.zeros(()))
        history = state[0] if self.sequence else None
        frame = head_and_hands[None]
        if self.sequence:
            # all zeros (a pose's [3, 3] entry is 1): a new stream, the frame fills the window
            empty = history[-1, 0, 3, 3] == 0
            history = torch.where(empty, frame.expand_as(history), history)
            window = torch.cat([history[1:], frame])
        else:
            window = frame
        C = None
        if self.canonicalize:
            C, C_inv = _canonical_frame_graph(head_and_hands[0], self.frame_matrix, self.one)
        body = self.core(_window_blocks(window, C, self.masked))
        if self.canonicalize:
            body = C_inv @ body
        return (body, window) if self.sequence else body


def export_streaming_onnx(
    model: HmdVAE,
    path: str | os.PathLike,
    canonicalize: str | None = None,
    opset: int | None = None,
    dynamo: bool = False,
) -> Path:
    """Write the streaming step of ``model`` as an ONNX graph (module docstring: inputs, outputs, state).

    model: an :class:`HmdVAE` of setting 1..4 in float32 (any device: the graph is built from a CPU copy of
        its weights, a snapshot). canonicalize: ``None`` (poses in the model's frame) or ``"headset"``
        (world coordinates in and out, for a model trained in the headset frame), as for
        :class:`StreamingPredictor`. opset: at least 17 (default) for the TorchScript-based exporter, 18
        (default) for ``dynamo=True``. dynamo: use torch's dynamo exporter (torch.export + onnxscript,
        about 5-25 s against 1 s; module docstring) instead of the TorchScript-based one.
    -> ``path``, written atomically (:mod:`hmdlib.atomic_write`); the graph's metadata records the setting,
    the history length, ``canonicalize`` and ``input_mask`` for :class:`OnnxStreamingPredictor`. A model
    with ``input_mask`` gets the ``valid`` input (module docstring); one without keeps the graph it had,
    and :class:`OnnxStreamingPredictor` holds its lost hands on the host, as StreamingPredictor does.
    Raises :class:`~hmdlib.errors.ConfigError` for what cannot be exported (setting 0, another dtype, an
    unknown ``canonicalize``, too low an opset, not an HmdVAE).
    """
    if not isinstance(model, HmdVAE):
        raise ConfigError(f"export_streaming_onnx: model must be an HmdVAE, got {type(model).__name__}")
    if model.setting == 0:
        raise ConfigError(
            "export_streaming_onnx needs a head-and-hands model (settings 1-4), got setting 0 (it encodes "
            "the full body)"
        )
    if canonicalize not in (None, "headset"):
        raise ConfigError(
            f"export_streaming_onnx: canonicalize must be None or 'headset', got {canonicalize!r}"
        )
    dtype = next(model.parameters()).dtype
    if dtype != torch.float32:
        raise ConfigError(
            f"export_streaming_onnx: the graph is float32; the model is {str(dtype).removeprefix('torch.')} "
            "(export a float32 copy: model.float())"
        )
    lowest = DYNAMO_OPSET if dynamo else OPSET
    opset = lowest if opset is None else opset
    if not isinstance(opset, int) or opset < lowest:
        exporter = "the dynamo exporter" if dynamo else "the TorchScript-based exporter"
        raise ConfigError(
            f"export_streaming_onnx: opset must be an integer >= {lowest} for {exporter}, got {opset!r}"
        )
    try:
        import onnx

        if dynamo:
            import onnxscript  # noqa: F401
    except ImportError as e:
        raise ImportError(f"export_streaming_onnx needs {e.name}: pip install 'hmdlib[onnx]'") from e
    was_training = model.training
    cpu_model = model if next(model.parameters()).device.type == "cpu" else _cpu_copy(model)
    try:
        with torch.no_grad():
            step = _OnnxStep(cpu_model.eval(), canonicalize == "headset").eval()
        T = model.encoder.history if model.is_sequence_model else 0
        frame = torch.eye(4).expand(3, 4, 4).contiguous()
        masked = model.input_mask
        args = (frame,) + ((torch.ones(3),) if masked else ()) + ((torch.zeros(T, 3, 4, 4),) if T else ())
        inputs = ["head_and_hands"] + (["valid"] if masked else []) + (["history"] if T else [])
        outputs = ["body", "next_history"] if T else ["body"]
        with warnings.catch_warnings(), torch.no_grad():
            warnings.simplefilter("ignore", torch.jit.TracerWarning)
            warnings.simplefilter("ignore", DeprecationWarning)  # the TorchScript exporter (module docstring)
            warnings.simplefilter("ignore", FutureWarning)
            names = dict(input_names=inputs, output_names=outputs, opset_version=opset)
            if dynamo:
                # it reports its progress on stdout and logs the torchvision ops it skips: library code
                # never prints
                with contextlib.redirect_stdout(io.StringIO()), _quiet_logger("torch.onnx"):
                    program = torch.onnx.export(step, args, None, dynamo=True, verbose=False, **names)
                graph = program.model_proto
            else:
                buffer = io.BytesIO()
                torch.onnx.export(step, args, buffer, dynamo=False, **names)
                graph = onnx.load_from_string(buffer.getvalue())
    finally:
        model.train(was_training)
    meta = {
        "setting": model.setting,
        "history": T,
        "canonicalize": canonicalize,
        "opset": opset,
        "input_mask": masked,
    }
    entry = graph.metadata_props.add()
    entry.key, entry.value = _META_KEY, json.dumps(meta)
    frame = "world coordinates" if canonicalize else "the model's frame"
    start = "; an all-zero history starts a new stream" if T else ""
    graph.doc_string = (
        f"hmdlib streaming step, setting {model.setting}: {inputs} -> {outputs} in {frame}{start}"
    )
    onnx.checker.check_model(graph)
    return atomic_write_bytes(path, graph.SerializeToString())


@contextlib.contextmanager
def _quiet_logger(name: str):
    """Raise a logger to ERROR for the block (its children inherit the level), then restore it."""
    logger = logging.getLogger(name)
    level = logger.level
    logger.setLevel(logging.ERROR)
    try:
        yield
    finally:
        logger.setLevel(level)


def _cpu_copy(model: HmdVAE) -> HmdVAE:
    return copy.deepcopy(model).cpu()


class OnnxStreamingPredictor:
    """:class:`StreamingPredictor`'s ``step`` / ``reset`` on an exported graph, run by onnxruntime (CPU).

    path: a file written by :func:`export_streaming_onnx` (its metadata gives the history length and the
    frame). threads: onnxruntime's intra-op threads (``None``: its default, all cores; 1 for the lowest
    latency at batch 1, as for torch). Each step validates its frame with StreamingPredictor's checks
    (:class:`~hmdlib.errors.StreamingInputError`, raised before any state changes) and takes the same inputs:
    [3, 4, 4] float32 CPU poses, or features [3, 12] / [36] in the model frame; -> [22, 4, 4] float32.
    """

    def __init__(self, path: str | os.PathLike, threads: int | None = None):
        try:
            import onnxruntime as ort
        except ImportError as e:
            raise ImportError("OnnxStreamingPredictor needs onnxruntime: pip install 'hmdlib[onnx]'") from e
        options = ort.SessionOptions()
        if threads is not None:
            options.intra_op_num_threads = threads
            options.inter_op_num_threads = 1
        self.session = ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])
        meta = self.session.get_modelmeta().custom_metadata_map.get(_META_KEY)
        if meta is None:
            raise ConfigError(
                f"{path}: not a graph written by export_streaming_onnx (no {_META_KEY} metadata)"
            )
        meta = json.loads(meta)
        self.setting, self.T, self.canonicalize = meta["setting"], meta["history"], meta["canonicalize"]
        self.input_mask = bool(meta.get("input_mask", False))  # graphs written before the mask have none
        self._expects = torch.empty(0, dtype=torch.float32)
        self._history = None
        self._hold = None if self.input_mask else _HandHold()
        self.reset()

    def reset(self) -> None:
        """Forget the history: the next step starts a new stream (its frame fills the whole window)."""
        if self.T:
            import numpy as np

            self._history = np.zeros((self.T, 3, 4, 4), dtype=np.float32)
        if self._hold is not None:
            self._hold.clear()

    def step(self, head_and_hands: Tensor, valid=None) -> Tensor:
        """The body for the newest frame: as :meth:`StreamingPredictor.step` (same inputs, same errors;
        ``valid`` too: the graph's ``valid`` input for a masked model, lost hands held for another)."""
        flags = _check_valid(valid)
        _, flags = _check_frame(head_and_hands, self._expects, self.canonicalize is not None, flags)
        x = _lost_joints_filled(head_and_hands, flags, self._hold)
        poses = x if x.shape == (3, 4, 4) else se3.from_features(x.reshape(3, 12))
        feed = {"head_and_hands": poses.detach().contiguous().numpy()}
        if self.input_mask:
            import numpy as np

            feed["valid"] = np.asarray(flags if flags is not None else [True] * 3, dtype=np.float32)
        if self.T:
            feed["history"] = self._history
            body, self._history = self.session.run(None, feed)  # only a successful run updates the state
        else:
            (body,) = self.session.run(None, feed)
        if self._hold is not None:
            self._hold.commit(x)
        return torch.from_numpy(body)
