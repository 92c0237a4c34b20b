"""One declarative study file per environment; run one with ``python -m study.run search_spaces/FILE``.

What the five default files (cartpole, acrobot, lunarlander, halfcheetah, hopper) share beyond the
defaults of study/spec.py, and why; each file's docstring says only what is its own.

- The tune stage tunes p = 1 alone. The threshold stage's default settings are ``baseline``: every p runs
  the p = 1 settings, so only p changes, and the tune stage's only result it uses is its best at p = 1.
  Each file's N configurations (update epochs x d_model: 9 for the discrete environments, 12 for MuJoCo)
  therefore each run once at p = 1, as a grid, with ASHA stopping the weak ones: at most N trials x 5
  seeds x half the budget = N/16 x the env steps of the threshold stage's first wave's 8 p (8 x 5 seeds x
  the budget), 0.56 for 9 and 0.75 for 12, where a search over p as well (24-32 trials over 8 p) cost
  1.5-2 x it and gave p = 1 only the few trials that happened to draw it. For ``"settings": "per_p"``
  (each p with its own tuned settings), sweep p as well: ``"subsample_fraction": {"choice": [1.0, 0.9,
  0.85, 0.8, 0.75, 0.7, 0.65, 0.5]}`` and ``"num_samples"`` of a few trials per p.
- The mechanism controls run beside subsample at p = 0.75 (the paper's claim) and 0.5: ``steps_matched``
  (every transition, the optimizer steps of subsample at that p) and ``resampled`` (subsample's minibatches,
  drawn afresh from all transitions every epoch). They tell a drop that comes from fewer gradient steps from
  one that comes from the dropped data; they are read beside the compared arm, never judged, and add 4 cells
  to the first wave's 8 (1.5 x its env steps), and again in a later wave that reopens 0.75 or 0.5.
- The gradient diagnostics (lag cosines, noise scales, design effect: the mechanism beside p*) are on, every
  4th update, which keeps their cost to about a quarter of what diagnosing every update costs.
- Threshold seeds come in waves of 5 where the answer is still open, up to a ``max`` above the default 20
  (30 or 40), and the stage has a ``budget`` in env steps on the whole stage: each file states its own,
  between its committed study's threshold env steps (results/<env>/record.json) and twice them, from the
  cost of a seed run there and what the committed study's design figures say more seeds can settle (the
  dry run's power plan prints them). The budget, not the count, is what stops the cheap studies.
- Those later waves go where they narrow the answer (``analysis.schedule``): the edge of the model-free
  walk, the model-based bound (the next p to claim and the tested p beside the estimated crossing), and
  the p of ``"settle"`` (default ``[0.75]``, the paper's claim) until each of its settleable criteria is
  decided; p = 1 joins every wave. The console and the report's "Waves" part say why each wave went where
  it did.
- Everything else is the default of study/spec.py: the preset's budget per seed run of the threshold stage
  (half of it per tune trial), the default p grid (1.0 ... 0.5) and 5 seeds per trial.
"""
