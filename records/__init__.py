"""The record layer: what a study leaves behind and every part reads.

Run names and tags (``names``), the MLflow layout and its queries (``store``), where the analysis reads
runs from (``source``: an MLflow experiment or an archive) and the portable archive format
(``archive``). It imports the core's metric names and nothing of ``analysis`` or ``study``; both of
them import it (docs/architecture.md draws the layers).
"""
