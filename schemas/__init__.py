"""Versioned schema files of the unified human motion data framework (data only), one per major version
(``unihumotion-1.json``). Installed as ``unihumotion.schemas``; read through
``importlib.resources.files("unihumotion.schemas")`` by :func:`unihumotion.schema.get_schema`."""
