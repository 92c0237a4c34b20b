"""Links into the MLflow UI (MLflow 3.18) that open a study's p comparison.

What the UI reads, found in its bundle (``mlflow/server/js/build/static/js``) and tried in headless
Chromium against ``mlflow ui`` on a finished study (``benchmarks/ui_screenshots.py`` redoes the check):

- The UI is a hash-routed single page app: ``<ui_url>/#/experiments/<id>/runs?<query>``.
  ``/#/experiments/<id>`` alone redirects to the GenAI overview in a fresh browser (the sidebar's
  GenAI / Model training switch defaults to GenAI), whatever the experiment's ``mlflow.experimentKind``;
  the ``/runs`` path with ``workflowType=machine_learning`` opens the runs table with the model-training
  sidebar.
- From the query, the runs page reads only its search facets (``searchFilter``, ``orderByKey``,
  ``orderByAsc``, ``startTime``, ``lifecycleFilter``, ``modelVersionFilter``, ``datasetsFilter``), the
  view mode ``compareRunsMode`` (``TABLE``, ``CHART``, ``ARTIFACT``), ``workflowType`` and
  ``viewStateShareKey``. Grouping, run visibility ("Show first 10" by default), the charts' search box,
  chosen columns and expanded rows are UI state the browser keeps in its localStorage per experiment: no
  query parameter sets them.
- The table nests child runs under their parents (collapsed) only while it is sorted by creation time,
  and then also fetches the parents of the matching runs (the threshold stage run, with every seed run
  hidden under it). Sorting by the ``subsample_fraction`` tag lists the seed runs flat and, descending,
  puts p = 1 first. Tag values sort as strings; for p in (0, 1] written as ``f"{p:g}"`` (``1``, ``0.9``,
  ``0.85``, ``0.8``, ...) string order is numeric order.
- The charts draw only the first 10 rows of the run list by default. Sorted this way, the first rows
  are p = 1 seeds, but only 10 of them when p = 1 has more (the seeds per p have no upper bound:
  ``seeds_per_trial`` and the seed waves set them), which is why the saved view shows every run; when
  grouped by p, a group counts as one row.
- ``viewStateShareKey=<key>`` (the "Views" menu's saved views) loads the experiment tag
  ``mlflow.sharedViewState.<key>``: a JSON envelope ``{"name", "createdAt", "updatedAt", "state"}``
  whose ``state`` is a JSON text of search facets and UI state (or the same, deflated, after
  ``deflate;``). It is ignored when the URL also names a search facet. Such a view can carry the
  grouping, "Show all runs", the charts' filter and the table's columns, so a link to it opens the whole
  comparison; it needs the tag written to the experiment (:func:`saved_view_tag`).

So :func:`runs_link` carries: the runs page of the model-training view, the filter to the threshold
stage's seed runs, the sort by p (flat rows, baseline first) and, optionally, the chart view. The user
sets by hand: "Group by" -> ``subsample_fraction``, the run-visibility menu (eye icon) -> "Show all runs"
when not grouped, and the charts' search box; the browser remembers these for the experiment.
:func:`saved_view_link` opens all of it at once, once :func:`saved_view_tag` is on the experiment.
"""

from __future__ import annotations

import json
import re
import time
from urllib.parse import quote, urlencode, urlsplit

from records.names import ROLE_TRIAL, STAGE_THRESHOLD, TAG_P, TAG_ROLE, TAG_STAGE
from trainables.ppo.metrics import CRITIC_LOSS, ENTROPY, EVAL_RETURN, EXPLAINED_VARIANCE, KL, VALUE_BIAS

THRESHOLD_TRIALS_FILTER = f"tags.{TAG_ROLE} = '{ROLE_TRIAL}' and tags.{TAG_STAGE} = '{STAGE_THRESHOLD}'"
"""MLflow search filter: the seed runs of the threshold stage."""

P_ORDER_KEY = f"tags.`{TAG_P}`"
"""The runs table's sort key for the p tag (the UI's form: ``tags.`<key>```)."""

WORKFLOW_TYPE = "machine_learning"
"""``workflowType`` of the UI's model-training view (the other value is ``genai``)."""

TABLE_VIEW = "TABLE"
"""``compareRunsMode`` of the runs table."""

CHART_VIEW = "CHART"
"""``compareRunsMode`` of the chart view."""

COMPARED_METRICS: tuple[str, ...] = (EVAL_RETURN, KL, ENTROPY, EXPLAINED_VARIANCE, VALUE_BIAS, CRITIC_LOSS)
"""The metrics whose charts the comparison looks at (the six stability metrics)."""

CHARTS_FILTER = "^(" + "|".join(re.escape(m) for m in COMPARED_METRICS) + ")$"
"""For the charts' search box, which takes a case-insensitive regular expression of metric names."""

SAVED_VIEW_KEY = "threshold-by-p"
"""The saved view's key: its experiment tag is ``mlflow.sharedViewState.<key>``."""

SAVED_VIEW_TAG_PREFIX = "mlflow.sharedViewState."
"""The UI's prefix of saved-view experiment tags."""

SAVED_VIEW_NAME = "threshold: compare p"
"""The name the UI's "Views" menu shows for the saved view."""

SAVED_VIEW_MAX_CHARS = 20_000
"""The UI refuses to save a view envelope longer than this; the one built here stays under it too."""

_ID = re.compile(r"[A-Za-z0-9_-]+")


def _base(ui_url: str) -> str:
    """``ui_url`` without a trailing slash, after checking it is an http(s) URL without query or fragment."""
    parts = urlsplit(ui_url)
    if parts.scheme not in ("http", "https") or not parts.netloc:
        raise ValueError(f"ui_url {ui_url!r} is not an http(s) URL like 'http://127.0.0.1:5000'")
    if parts.query or parts.fragment or "#" in ui_url:
        raise ValueError(f"ui_url {ui_url!r} has a query or fragment; give the UI's root, e.g. "
                         "'http://127.0.0.1:5000' or 'https://host/prefix'")
    return ui_url.rstrip("/")


def _check_id(value: str, what: str) -> str:
    """``value`` if it can stand in a URL path as an MLflow id, else a ValueError naming ``what``."""
    if not isinstance(value, str) or not _ID.fullmatch(value):
        raise ValueError(f"{what} {value!r} is not an MLflow id (letters, digits, '_' or '-', e.g. '1')")
    return value


def _query(params: dict[str, str]) -> str:
    # Everything percent-encoded (spaces as %20, quotes, backticks) so a terminal keeps the link whole.
    return urlencode(params, quote_via=quote, safe="")


def runs_link(ui_url: str, experiment_id: str, *, charts: bool = False) -> str:
    """The UI URL of the threshold stage's seed runs of an experiment, one flat row per seed run, p = 1 first.

    ``ui_url`` is the UI's root (``http://127.0.0.1:5000``); ``experiment_id`` the experiment's id
    (``"1"``); ``charts`` opens the chart view instead of the table.
    The URL carries the runs page in the model-training view, the filter
    :data:`THRESHOLD_TRIALS_FILTER` and the sort by the p tag, descending (which also lists the seed
    runs flat instead of under their collapsed stage run). MLflow 3.18 lets no URL parameter group the
    rows or change the charts' "Show first 10" run limit: the user picks "Group by" ->
    ``subsample_fraction`` (then each p is one row of the limit) or "Show all runs" in the eye-icon menu.
    """
    base = _base(ui_url)
    _check_id(experiment_id, "experiment_id")
    params = {
        "workflowType": WORKFLOW_TYPE,
        "searchFilter": THRESHOLD_TRIALS_FILTER,
        "orderByKey": P_ORDER_KEY,
        "orderByAsc": "false",
    }
    if charts:
        params["compareRunsMode"] = CHART_VIEW
    return f"{base}/#/experiments/{experiment_id}/runs?{_query(params)}"


def saved_view_state() -> dict[str, object]:
    """The saved view's state: the search facets of :func:`runs_link`, grouping by p, every run shown
    in the charts, the charts' search set to :data:`CHARTS_FILTER`, and the compared metrics' last
    values as the table's columns (a group row shows their mean over the group's seeds).

    Keys the state leaves out take the UI's defaults when the view is opened.
    """
    return {
        "searchFilter": THRESHOLD_TRIALS_FILTER,
        "orderByKey": P_ORDER_KEY,
        "orderByAsc": False,
        "groupBy": {"aggregateFunction": "average", "groupByKeys": [{"mode": "tag", "groupByData": TAG_P}]},
        "runsHiddenMode": "SHOW_ALL",
        "chartsSearchFilter": CHARTS_FILTER,
        "selectedColumns": [f"metrics.`{m}`" for m in COMPARED_METRICS],
    }


def saved_view_tag(created_ms: int | None = None) -> tuple[str, str]:
    """The experiment tag (key, value) that defines the saved view :data:`SAVED_VIEW_NAME`.

    ``created_ms``: the view's creation time in ms since the epoch (default: now). Written to the
    study's experiment (``MlflowClient().set_experiment_tag(experiment_id, *saved_view_tag())``), the
    view appears in the runs page's "Views" menu and :func:`saved_view_link` opens it.
    """
    if created_ms is None:
        created_ms = int(time.time() * 1000)
    if not isinstance(created_ms, int) or isinstance(created_ms, bool) or created_ms < 0:
        raise ValueError(f"created_ms {created_ms!r} is not a non-negative int of ms since the epoch")
    envelope = {"name": SAVED_VIEW_NAME, "createdAt": created_ms, "updatedAt": created_ms,
                "state": json.dumps(saved_view_state(), separators=(",", ":"))}
    return SAVED_VIEW_TAG_PREFIX + SAVED_VIEW_KEY, json.dumps(envelope, separators=(",", ":"))


def saved_view_link(ui_url: str, experiment_id: str, *, charts: bool = True) -> str:
    """The UI URL that opens the saved view of :func:`saved_view_tag` (grouped by p, all runs shown).

    Only useful once that tag is on the experiment; otherwise the UI says the share key does not exist.
    ``charts`` (default) opens the chart view, else the table. The URL must name no search facet, or
    the UI ignores the saved view; the UI shows a "You're viewing a shared view" banner and keeps the
    user's own remembered view untouched unless they choose "Override saved view".
    """
    base = _base(ui_url)
    _check_id(experiment_id, "experiment_id")
    params = {"workflowType": WORKFLOW_TYPE, "viewStateShareKey": SAVED_VIEW_KEY,
              "compareRunsMode": CHART_VIEW if charts else TABLE_VIEW}
    return f"{base}/#/experiments/{experiment_id}/runs?{_query(params)}"


def run_link(ui_url: str, experiment_id: str, run_id: str, artifact: str | None = None) -> str:
    """The UI URL of one run's page (Overview tab), or of one of its artifacts (``artifact="report.md"``).

    For the analysis run, ``artifact="report.md"`` opens the rendered threshold report.
    """
    base = _base(ui_url)
    _check_id(experiment_id, "experiment_id")
    _check_id(run_id, "run_id")
    path = f"/experiments/{experiment_id}/runs/{run_id}"
    if artifact is not None:
        parts = artifact.strip("/").split("/")
        if not artifact.strip("/") or any(p in ("", ".", "..") for p in parts):
            raise ValueError(f"artifact {artifact!r} is not a relative artifact path like 'report.md'")
        path += "/artifacts/" + "/".join(quote(p, safe="") for p in parts)
    return f"{base}/#{path}?{_query({'workflowType': WORKFLOW_TYPE})}"
