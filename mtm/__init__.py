"""Multi-Transmotion: a pre-trained transformer for multimodal human motion prediction."""

from .inference.api import Prediction, Predictor, load

__all__ = ["Prediction", "Predictor", "load"]
