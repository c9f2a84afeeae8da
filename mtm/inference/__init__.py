"""From a checkpoint to predictions: loading (:mod:`.loading`), the ensemble and test-time-mirroring wrappers
(:mod:`.wrappers`), the Python API behind ``mtm.load`` (:mod:`.api`) and ``mtm predict`` (:mod:`.predict`)."""
