"""One declarative study file per environment; run one with ``python -m study.run search_spaces/FILE``.

What the five default files share beyond the defaults of study/spec.py:

- The mechanism controls run beside subsample at p = 0.75 (the paper's claim) and 0.5: ``steps_matched``
  (every transition, the optimizer steps of subsample at that p) and ``resampled`` (subsample's minibatches,
  drawn afresh from all transitions every epoch). They tell a drop that comes from fewer gradient steps from
  one that comes from the dropped data; they are read beside the compared arm, never judged, and add 4 cells
  to the first wave's 8 (1.5 x its env steps), and again in a later wave that reopens 0.75 or 0.5.
- The gradient diagnostics (lag cosines, noise scales, design effect: the mechanism beside p*) are on, every
  4th update, which keeps their cost to about a quarter of what diagnosing every update costs.
"""
