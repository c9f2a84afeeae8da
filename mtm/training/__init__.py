"""Training: the loop (:mod:`.loop`), ensembles' members side by side (:mod:`.members`), starting from pre-trained
weights (:mod:`.init`), and :func:`train`, which picks between them (:mod:`.run`)."""

from .run import train

__all__ = ["train"]
