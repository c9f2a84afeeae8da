"""The models and what they are trained with: Multi-Transmotion (:mod:`.transformer`), the LSTM baseline
(:mod:`.lstm`), the non-learned baselines (:mod:`.baselines`), the losses (:mod:`.losses`), and the size of a
config's model before it is built (:mod:`.sizing`)."""

from .transformer import MultiTransmotion

__all__ = ["MultiTransmotion"]
