"""Per-dataset converters (one module each) behind the interface in :mod:`converters.base`."""

from .base import Converter, ConverterOption, SequenceRef
from .registry import available, get_converter

__all__ = ["Converter", "ConverterOption", "SequenceRef", "available", "get_converter"]
