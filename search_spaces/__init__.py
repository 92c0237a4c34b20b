"""One declarative study file per environment; run one with ``python -m study.run search_spaces/FILE``."""
