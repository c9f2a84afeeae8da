"""``mtm experiment``: the recipe format (:mod:`.recipe`, the shipped recipes are this folder's TOML files), the plan
of a recipe (:mod:`.plan`), the runner (:mod:`.runner`, with :mod:`.quick`'s synthetic data for ``--quick``), the
report (:mod:`.report`), and the shipped pre-training, which trains in resumable pieces (:mod:`.pretraining`)."""
