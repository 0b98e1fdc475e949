"""The paper's chromosome-level EDA with PRRT-Connect, on numpy and scipy.

Entry points: :func:`learner.eda.learn` (the whole loop), :func:`learner.eda.generate_paths` (one
PRRT-Connect population), :func:`learner.fitness.fitness` (eq. 1–2), the demonstrations
(:mod:`learner.demos`), arenas (:mod:`learner.arena`) and parameters (:mod:`learner.params`).
"""
