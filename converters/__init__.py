"""Per-dataset converters (one module each) behind the interface in :mod:`unihumotion.converters.base`.

Installed as ``unihumotion.converters`` (the folder stays at the top of the repository). Converters import only
the core of ``unihumotion`` (schema, sequence, tables, rawio, ...) and this package's ``base``; never each other,
never the pipeline (``unihumotion.convert``, the CLI)."""

from .base import Converter, ConverterOption, SequenceRef
from .registry import available, get_converter

__all__ = ["Converter", "ConverterOption", "SequenceRef", "available", "get_converter"]
