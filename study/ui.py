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

from records.names import (CONTROL_METHODS, JUDGED_FINAL_RETURN, ROLE_TRIAL, STAGE_THRESHOLD, TAG_GROUP,
                           TAG_METHOD, TAG_ROLE, TAG_STAGE, judged_key)
from trainables.ppo.metrics import CRITIC_LOSS, ENTROPY, EVAL_RETURN, EXPLAINED_VARIANCE, KL_AFTER, VALUE_BIAS

THRESHOLD_TRIALS_FILTER = f"tags.{TAG_ROLE} = '{ROLE_TRIAL}' and tags.{TAG_STAGE} = '{STAGE_THRESHOLD}'"
"""MLflow search filter: the seed runs of the threshold stage (every arm)."""

COMPARED_FILTER = THRESHOLD_TRIALS_FILTER + "".join(f" and tags.{TAG_METHOD} != '{m}'" for m in CONTROL_METHODS)
"""The threshold stage's compared arm: p = 1 (vanilla) and subsample at each p, no control arm (MLflow's
search has no ``or``, so the control methods are excluded one by one)."""

CONTROLS_FILTER = THRESHOLD_TRIALS_FILTER + f" and tags.{TAG_METHOD} != 'subsample'"
"""The control arms at their p with the p = 1 baseline (method vanilla) beside them."""

P_ORDER_KEY = f"tags.`{TAG_GROUP}`"
"""The runs table's sort key: the group tag (the UI's form: ``tags.`<key>```), whose text order,
descending, is p descending (the baseline ``1 vanilla`` first), then the arm."""

WORKFLOW_TYPE = "machine_learning"
"""``workflowType`` of the UI's model-training view (the other value is ``genai``)."""

TABLE_VIEW = "TABLE"
"""``compareRunsMode`` of the runs table."""

CHART_VIEW = "CHART"
"""``compareRunsMode`` of the chart view."""

COMPARED_METRICS: tuple[str, ...] = (EVAL_RETURN, KL_AFTER, ENTROPY, EXPLAINED_VARIANCE, VALUE_BIAS, CRITIC_LOSS)
"""The logged metrics the six stability criteria judge, with the judged KL (``kl_after`` by default;
the study's ``kl_estimate``)."""


def compared_metrics(kl_estimate: str | None = None) -> tuple[str, ...]:
    """:data:`COMPARED_METRICS` with ``kl_estimate`` (``kl_after`` or ``kl``) as the judged KL."""
    return tuple((kl_estimate or KL_AFTER) if m == KL_AFTER else m for m in COMPARED_METRICS)


def charts_filter(kl_estimate: str | None = None) -> str:
    """For the charts' search box (a case-insensitive regular expression of metric names): the per-update
    curves of the judged metrics."""
    return "^(" + "|".join(re.escape(m) for m in compared_metrics(kl_estimate)) + ")$"


CHARTS_FILTER = charts_filter()
"""The charts' search for the judged curves (with ``kl_after``, not the in-update ``kl``)."""

JUDGED_WINDOWS: tuple[str, ...] = ("tail", "learning")


def judged_columns(kl_estimate: str | None = None) -> tuple[str, ...]:
    """The per-seed values the report compares (``study.views``), as metric keys: the final return, then
    per metric its tail and learning levels and noise."""
    keys = [JUDGED_FINAL_RETURN]
    for metric in compared_metrics(kl_estimate)[1:]:
        keys += [judged_key(metric, f"{kind}_{w}") for kind in ("level", "variability") for w in JUDGED_WINDOWS]
    return tuple(keys)


JUDGED_CHARTS_FILTER = "^judged/"
"""The charts' search for the judged per-seed values (one bar per group: their mean over its seeds)."""

SAVED_VIEW_KEY = "threshold-by-p"
"""The compared arm's saved view's key: its experiment tag is ``mlflow.sharedViewState.<key>``."""

CONTROLS_VIEW_KEY = "threshold-controls"
"""The control arms' saved view's key."""

SAVED_VIEW_TAG_PREFIX = "mlflow.sharedViewState."
"""The UI's prefix of saved-view experiment tags."""

SAVED_VIEW_NAME = "threshold: compare p"
"""The name the UI's "Views" menu shows for the compared arm's saved view."""

CONTROLS_VIEW_NAME = "threshold: control arms"
"""The name the UI's "Views" menu shows for the control arms' saved view."""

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
        "searchFilter": COMPARED_FILTER,
        "orderByKey": P_ORDER_KEY,
        "orderByAsc": "false",
    }
    if charts:
        params["compareRunsMode"] = CHART_VIEW
    return f"{base}/#/experiments/{experiment_id}/runs?{_query(params)}"


TABLE_LEAD_COLUMNS: tuple[str, ...] = ("attributes.`Run Name`", "runDateAndNestInfo", "duration")
"""The UI's column ids of the run name, "Created" and "Duration" columns, kept before the judged values."""


def column_width(column: str) -> int:
    """Pixels for a table column whose header is ``column``'s metric key shown whole (about 7 px a
    character in the UI's header font, plus the sort icon), between 120 and 320."""
    key = column.split("`")[1] if "`" in column else column
    return max(120, min(320, 7 * len(key) + 40))


def saved_view_state(kl_estimate: str | None = None, controls: bool = False) -> dict[str, object]:
    """A saved view's state: the seed runs of the compared arm (``controls``: the control arms with the
    p = 1 baseline) sorted and grouped by the group tag (one group per p and arm, arms never mixed),
    every run shown in the charts, the charts' search set to the judged per-seed values
    (:data:`JUDGED_CHARTS_FILTER`: bar charts, no per-update history to load), and those values as the
    table's columns (a group row shows their mean over the group's seeds). The judged curves are one
    search away (:func:`charts_filter`).

    Keys the state leaves out take the UI's defaults when the view is opened.
    """
    columns = [f"metrics.`{m}`" for m in judged_columns(kl_estimate)]
    return {
        "searchFilter": CONTROLS_FILTER if controls else COMPARED_FILTER,
        "orderByKey": P_ORDER_KEY,
        "orderByAsc": False,
        "groupBy": {"aggregateFunction": "average", "groupByKeys": [{"mode": "tag", "groupByData": TAG_GROUP}]},
        "runsHiddenMode": "SHOW_ALL",
        "chartsSearchFilter": JUDGED_CHARTS_FILTER,
        "selectedColumns": columns,
        # The UI sorts metric columns by name; the order and widths below put the final return first and
        # leave each header whole (a column's id is its selectedColumns entry).
        "columnOrder": [*TABLE_LEAD_COLUMNS, *columns],
        "columnWidths": {c: column_width(c) for c in columns},
    }


def _envelope(name: str, state: dict[str, object], created_ms: int | None) -> str:
    if created_ms is None:
        created_ms = int(time.time() * 1000)
    if not isinstance(created_ms, int) or isinstance(created_ms, bool) or created_ms < 0:
        raise ValueError(f"created_ms {created_ms!r} is not a non-negative int of ms since the epoch")
    envelope = {"name": name, "createdAt": created_ms, "updatedAt": created_ms,
                "state": json.dumps(state, separators=(",", ":"))}
    return json.dumps(envelope, separators=(",", ":"))


def saved_view_tag(created_ms: int | None = None, kl_estimate: str | None = None) -> tuple[str, str]:
    """The experiment tag (key, value) that defines the saved view :data:`SAVED_VIEW_NAME`.

    ``created_ms``: the view's creation time in ms since the epoch (default: now). Written to the
    study's experiment (``MlflowClient().set_experiment_tag(experiment_id, *saved_view_tag())``), the
    view appears in the runs page's "Views" menu and :func:`saved_view_link` opens it.
    """
    return (SAVED_VIEW_TAG_PREFIX + SAVED_VIEW_KEY,
            _envelope(SAVED_VIEW_NAME, saved_view_state(kl_estimate), created_ms))


def controls_view_tag(created_ms: int | None = None, kl_estimate: str | None = None) -> tuple[str, str]:
    """The experiment tag (key, value) of the saved view :data:`CONTROLS_VIEW_NAME` (the control arms
    at their p, the p = 1 baseline beside them); ``saved_view_link(..., controls=True)`` opens it."""
    return (SAVED_VIEW_TAG_PREFIX + CONTROLS_VIEW_KEY,
            _envelope(CONTROLS_VIEW_NAME, saved_view_state(kl_estimate, controls=True), created_ms))


def saved_view_tags(created_ms: int | None = None, kl_estimate: str | None = None) -> list[tuple[str, str]]:
    """Both saved views' experiment tags."""
    return [saved_view_tag(created_ms, kl_estimate), controls_view_tag(created_ms, kl_estimate)]


def saved_view_link(ui_url: str, experiment_id: str, *, charts: bool = False, controls: bool = False) -> str:
    """The UI URL that opens a saved view of :func:`saved_view_tags` (the compared arm's, or with
    ``controls`` the control arms'), grouped by p and arm, all runs shown.

    Only useful once the tag is on the experiment; otherwise the UI says the share key does not exist.
    ``charts`` opens the chart view, else (default) the table of judged values. The URL must name no
    search facet, or the UI ignores the saved view; the UI shows a "You're viewing a shared view" banner
    and keeps the user's own remembered view untouched unless they choose "Override saved view".
    """
    base = _base(ui_url)
    _check_id(experiment_id, "experiment_id")
    params = {"workflowType": WORKFLOW_TYPE, "viewStateShareKey": CONTROLS_VIEW_KEY if controls else SAVED_VIEW_KEY,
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
