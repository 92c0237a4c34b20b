"""``python -m study.report``: write the threshold report of a study from its MLflow record.

The code is :mod:`analysis.report` (the analysis has a package of its own); this module is the command.
"""

from __future__ import annotations

import sys

from analysis.report import main

if __name__ == "__main__":
    sys.exit(main())
