"""Models: the decoder (z -> SMPL-22 pose), the pose and sequence encoders, the five settings of Section 4."""

from hmdlib.models.blocks import ConvResidualBlock, ResidualBlock, init_parameters
from hmdlib.models.decoder import DecodedPose, PoseDecoder
from hmdlib.models.encoders import PoseEncoder, SequenceEncoder
from hmdlib.models.predict import encode_every_frame, frame_features, predict
from hmdlib.models.streaming import StreamingPredictor
from hmdlib.models.vae import BODY_DIM, HEAD_AND_HANDS_DIM, HmdVAE, build_model

__all__ = [
    "BODY_DIM",
    "HEAD_AND_HANDS_DIM",
    "ConvResidualBlock",
    "DecodedPose",
    "HmdVAE",
    "PoseDecoder",
    "PoseEncoder",
    "ResidualBlock",
    "SequenceEncoder",
    "StreamingPredictor",
    "build_model",
    "encode_every_frame",
    "frame_features",
    "init_parameters",
    "predict",
]
