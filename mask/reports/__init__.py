"""`make figures`: MLflow queries -> figures (PNG, PDF), tables (Markdown, LaTeX) and the claims check.

Modules: ``catalog`` (the paper's figures and the series each expects), ``queries`` (MLflow), ``aggregate``
(grouping, curves, statistics), ``style`` + ``figures`` (plots), ``tables``, ``claims``, ``k_ablation`` (Figure
4's numbers and the table beside it), ``generic`` (any other experiment file), ``robustness``, ``fidelity``,
``ablation``, ``ladder`` (the component ladders' verdicts), ``diagnosis`` (the Hallway Group plateau
diagnosis), ``study`` (an Optuna study's report), ``build`` (the entry point, ``build_all``). The episode-trace
format they read is ``mask.traces``.
"""
