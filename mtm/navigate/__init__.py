"""Robot navigation with the predictor (the paper's appendix Table 5): CrowdNav crowds simulated by JuPedSim, a
social-force robot repelled by the humans' current and predicted positions, paired evaluation over seeded
episodes, Trajnet++ training scenes, and an animation. ``mtm navigate simulate|run``; see docs/navigation.md.

Modules: ``scenario`` (episodes), ``navigator`` (robot and collision geometry), ``predictors`` (none, cv, oracle,
mtm), ``evaluate`` (episodes, metrics, intervals), ``trajnet`` (the Trajnet++ tree), ``animate`` (the GIF).
"""
