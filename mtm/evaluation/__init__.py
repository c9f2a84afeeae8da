"""Scoring predictions: the metrics (:mod:`.metrics`, Trajnet++'s interaction metrics in :mod:`.trajnet_metrics`),
``mtm eval`` (:mod:`.evaluate`) and the plots of predicted scenes (:mod:`.plot`)."""
