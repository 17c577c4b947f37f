"""Image-based controllers h: Y -> U, the policies whose safety is predicted."""

from safepred.controllers.base import Controller, NoisyController, RandomController
from safepred.controllers.cnn import CNNPolicy, ImagePolicyController

__all__ = ["CNNPolicy", "Controller", "ImagePolicyController", "NoisyController",
           "RandomController"]
