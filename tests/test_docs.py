"""The generated documents agree with the schema file and the converters."""

from unihumotion.docs import render_datasets_md, render_schema_md
from unihumotion.schema import get_schema

from .conftest import REPO


def test_generated_docs_are_current():
    assert (REPO / "docs" / "schema.md").read_text() == render_schema_md(), "run `unihumotion docs`"
    assert (REPO / "docs" / "datasets.md").read_text() == render_datasets_md(), "run `unihumotion docs`"


def test_every_converter_documents_its_raw_tree():
    text = render_datasets_md()
    for name in get_schema().datasets:
        assert f"## `{name}`" in text and "Not available" not in text
