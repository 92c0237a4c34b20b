"""study.ui: the MLflow UI links' parts, the saved view's tag, and the UI bundle facts they rest on.

The links were checked in headless Chromium against a real ``mlflow ui`` (benchmarks/ui_screenshots.py,
run by hand: CI has no browser). Here: each URL's parts, bad input, the saved-view tag through a real
MLflow sqlite store, and that the installed MLflow's UI bundle still holds the names the links use.
"""

from __future__ import annotations

import json
import re
from pathlib import Path
from urllib.parse import parse_qs

import mlflow
import pytest
from mlflow.tracking import MlflowClient

from records.names import TAG_GROUP, group_name
from study.ui import (CHARTS_FILTER, COMPARED_FILTER, COMPARED_METRICS, CONTROLS_FILTER, CONTROLS_VIEW_KEY,
                      CONTROLS_VIEW_NAME, JUDGED_CHARTS_FILTER, P_ORDER_KEY, SAVED_VIEW_KEY, SAVED_VIEW_MAX_CHARS,
                      SAVED_VIEW_NAME, SAVED_VIEW_TAG_PREFIX, THRESHOLD_TRIALS_FILTER, charts_filter,
                      controls_view_tag, judged_columns, run_link, runs_link, saved_view_link, saved_view_state,
                      saved_view_tag)
from trainables.ppo.metrics import KL, KL_AFTER, METRIC_NAMES, STABILITY_METRICS

UI = "http://127.0.0.1:5000"


def split_link(url: str) -> tuple[str, str, dict[str, list[str]]]:
    """(the part before '#', the route inside the fragment, its query as parse_qs gives it)."""
    before, sep, fragment = url.partition("#")
    assert sep == "#", url
    route, _, query = fragment.partition("?")
    return before, route, parse_qs(query, keep_blank_values=True, strict_parsing=True)


def test_runs_link_parts() -> None:
    before, route, query = split_link(runs_link(UI, "7"))
    assert before == UI + "/"
    assert route == "/experiments/7/runs"
    assert query == {
        "workflowType": ["machine_learning"],
        "searchFilter": ["tags.role = 'trial' and tags.stage = 'threshold' and tags.method != 'steps_matched' "
                         "and tags.method != 'resampled'"],
        "orderByKey": ["tags.`group`"],
        "orderByAsc": ["false"],
    }


def test_runs_link_charts_and_prefix() -> None:
    before, route, query = split_link(runs_link("https://host.example/mlflow/", "12", charts=True))
    assert before == "https://host.example/mlflow/"
    assert route == "/experiments/12/runs"
    assert query["compareRunsMode"] == ["CHART"]
    assert query["searchFilter"] == [COMPARED_FILTER]
    assert COMPARED_FILTER.startswith(THRESHOLD_TRIALS_FILTER) and CONTROLS_FILTER.startswith(THRESHOLD_TRIALS_FILTER)


def test_links_need_no_quoting_by_a_terminal() -> None:
    # Spaces, quotes and backticks percent-encoded: a terminal or Markdown keeps the link whole.
    for url in (runs_link(UI, "1"), runs_link(UI, "1", charts=True), saved_view_link(UI, "1"),
                run_link(UI, "1", "abc123", "report.md")):
        assert re.fullmatch(r"[A-Za-z0-9:/._#?&=%-]+", url), url


def test_group_sort_key_orders_p_as_numbers_baseline_first() -> None:
    # The UI sorts the tag as text; for p written as f"{p:g}" and the arm after it, text order is p order.
    assert P_ORDER_KEY == f"tags.`{TAG_GROUP}`"
    grid = [1.0, 0.9, 0.85, 0.8, 0.75, 0.7, 0.65, 0.5, 0.25, 0.1, 0.05]
    groups = [group_name(f"{p:g}", "vanilla" if p == 1 else "subsample") for p in grid]
    assert sorted(groups, reverse=True) == groups and groups[0] == "1 vanilla"
    arms = sorted([group_name("0.75", m) for m in ("subsample", "steps_matched", "resampled")], reverse=True)
    assert arms == ["0.75 subsample", "0.75 steps_matched", "0.75 resampled"]
    assert group_name("0.75", "vanilla") == "0.75 subsample" and group_name("1", "subsample") == "1 vanilla"


def test_saved_view_link_parts() -> None:
    before, route, query = split_link(saved_view_link(UI + "/", "3"))
    assert before == UI + "/"
    assert route == "/experiments/3/runs"
    assert query == {"workflowType": ["machine_learning"], "viewStateShareKey": [SAVED_VIEW_KEY],
                     "compareRunsMode": ["TABLE"]}
    _, _, charts = split_link(saved_view_link(UI, "3", charts=True, controls=True))
    assert charts["compareRunsMode"] == ["CHART"] and charts["viewStateShareKey"] == [CONTROLS_VIEW_KEY]
    # A search facet in the URL makes the UI ignore the saved view.
    facets = {"searchFilter", "orderByKey", "orderByAsc", "startTime", "lifecycleFilter",
              "modelVersionFilter", "datasetsFilter"}
    assert not facets & set(query)


def test_run_link_parts() -> None:
    _, route, query = split_link(run_link(UI, "1", "5feac266"))
    assert route == "/experiments/1/runs/5feac266"
    assert query == {"workflowType": ["machine_learning"]}
    _, route, _ = split_link(run_link(UI, "1", "5feac266", "plots/CartPole-v1 curves.png"))
    assert route == "/experiments/1/runs/5feac266/artifacts/plots/CartPole-v1%20curves.png"


@pytest.mark.parametrize(("ui_url", "match"), [
    ("127.0.0.1:5000", "not an http"),
    ("ftp://host", "not an http"),
    ("http://", "not an http"),
    ("http://127.0.0.1:5000/#/experiments/1", "query or fragment"),
    ("http://127.0.0.1:5000/?x=1", "query or fragment"),
])
def test_bad_ui_url(ui_url: str, match: str) -> None:
    for make in (lambda: runs_link(ui_url, "1"), lambda: saved_view_link(ui_url, "1"),
                 lambda: run_link(ui_url, "1", "abc")):
        with pytest.raises(ValueError, match=match):
            make()


@pytest.mark.parametrize("bad", ["", "1/2", "1?x", "a b", "1#"])
def test_bad_ids(bad: str) -> None:
    with pytest.raises(ValueError, match=f"experiment_id {re.escape(repr(bad))} is not an MLflow id"):
        runs_link(UI, bad)
    with pytest.raises(ValueError, match=f"run_id {re.escape(repr(bad))} is not an MLflow id"):
        run_link(UI, "1", bad)
    with pytest.raises(ValueError, match="experiment_id 1 is not"):
        saved_view_link(UI, 1)  # type: ignore[arg-type]


@pytest.mark.parametrize("bad", ["", "/", "../x", "a/../b", "a//b"])
def test_bad_artifact(bad: str) -> None:
    with pytest.raises(ValueError, match="not a relative artifact path"):
        run_link(UI, "1", "abc", bad)


def test_charts_filter_matches_the_judged_metrics_only() -> None:
    # The UI applies it as new RegExp(filter, "i") to each chart's metric name: the judged kl_after, not kl.
    judged = sorted(KL_AFTER if m == KL else m for m in STABILITY_METRICS)
    assert sorted(COMPARED_METRICS) == judged
    pattern = re.compile(CHARTS_FILTER, re.IGNORECASE)
    assert sorted(m for m in METRIC_NAMES if pattern.search(m)) == judged
    assert not pattern.search("kl") and not pattern.search("entropy_squashed")
    assert re.compile(charts_filter("kl")).search("kl") and not re.compile(charts_filter("kl")).search("kl_after")
    # The judged values' chart filter keeps exactly the judged columns.
    columns = judged_columns()
    assert len(columns) == 1 + 5 * 4 and all(re.search(JUDGED_CHARTS_FILTER, c) for c in columns)
    assert not any(re.search(JUDGED_CHARTS_FILTER, m) for m in METRIC_NAMES)


def test_saved_view_tag_envelope() -> None:
    key, value = saved_view_tag(1_700_000_000_000)
    assert key == SAVED_VIEW_TAG_PREFIX + SAVED_VIEW_KEY == "mlflow.sharedViewState.threshold-by-p"
    assert len(value) <= SAVED_VIEW_MAX_CHARS
    envelope = json.loads(value)
    # The UI's envelope check: string name, number createdAt, string state (updatedAt optional number).
    assert envelope == {"name": SAVED_VIEW_NAME, "createdAt": 1_700_000_000_000,
                        "updatedAt": 1_700_000_000_000, "state": envelope["state"]}
    state = json.loads(envelope["state"])
    assert state == saved_view_state()
    assert state["searchFilter"] == COMPARED_FILTER
    assert state["groupBy"] == {"aggregateFunction": "average",
                                "groupByKeys": [{"mode": "tag", "groupByData": TAG_GROUP}]}
    assert state["runsHiddenMode"] == "SHOW_ALL"
    assert state["chartsSearchFilter"] == JUDGED_CHARTS_FILTER
    # The table's column ids are "<type>.`<key>`" (the UI's canonical sort and column key).
    assert state["selectedColumns"] == [f"metrics.`{m}`" for m in judged_columns()]
    # The UI sorts metric columns by name unless the state orders them: the final return first, after the
    # run name, creation and duration columns, each header wide enough for its name.
    assert state["columnOrder"][3:] == state["selectedColumns"] and state["columnOrder"][3] == "metrics.`judged/final return`"
    assert all(7 * len(c.split("`")[1]) <= w <= 320 for c, w in state["columnWidths"].items())
    assert set(state["columnWidths"]) == set(state["selectedColumns"])
    key, value = controls_view_tag(5)
    controls = json.loads(value)
    assert key == SAVED_VIEW_TAG_PREFIX + CONTROLS_VIEW_KEY and controls["name"] == CONTROLS_VIEW_NAME
    assert json.loads(controls["state"]) == {**state, "searchFilter": CONTROLS_FILTER}
    assert len(value) <= SAVED_VIEW_MAX_CHARS


def test_saved_view_tag_default_time_and_bad_time() -> None:
    created = json.loads(saved_view_tag()[1])["createdAt"]
    assert isinstance(created, int) and created > 1_700_000_000_000
    for bad in (-1, 1.5, True, "0"):
        with pytest.raises(ValueError, match="is not a non-negative int of ms"):
            saved_view_tag(bad)  # type: ignore[arg-type]


def test_saved_view_tag_through_real_mlflow(tmp_path: Path) -> None:
    client = MlflowClient(f"sqlite:///{tmp_path / 'mlflow.db'}")
    exp_id = client.create_experiment("study", artifact_location=str(tmp_path / "artifacts"))
    key, value = saved_view_tag(123)
    client.set_experiment_tag(exp_id, key, value)
    assert client.get_experiment(exp_id).tags[key] == value  # MLflow takes the key and the whole value


# The installed MLflow's UI bundle: the names and values the links and the saved view rely on. When an
# MLflow upgrade changes one, this fails; recheck study/ui.py with benchmarks/ui_screenshots.py.
BUNDLE_FACTS = {
    "the runs page route": '"/experiments/:experimentId/runs"',
    "the search facets read from the URL":
        '["searchFilter","orderByKey","orderByAsc","startTime","lifecycleFilter","modelVersionFilter",'
        '"datasetsFilter"]',
    "the view-mode parameter": '"compareRunsMode"',
    "the chart view-mode value": 'value:"CHART"',
    "the workflow-type parameter": '"workflowType"',
    "the model-training workflow type": 'MACHINE_LEARNING="machine_learning"',
    "the saved-view URL parameter": '"viewStateShareKey"',
    "the saved-view tag prefix": '"mlflow.sharedViewState."',
    "the UI state a saved view carries":
        '["selectedColumns","columnOrder","columnWidths","runsExpanded","runsPinned","runsHidden",'
        '"runsVisibilityMap","runsHiddenMode","compareRunCharts","compareRunSections","viewMaximized",'
        '"runListHidden","isAccordionReordered","groupBy","groupsExpanded","autoRefreshEnabled",'
        '"useGroupedValuesInCharts","hideEmptyCharts","globalLineChartConfig","chartsSearchFilter"]',
    "the UI state a saved view leaves out":
        '["runsExpanded","runsPinned","runsHidden","runsVisibilityMap","autoRefreshEnabled"]',
    "the show-all visibility mode": 'SHOWALL="SHOW_ALL"',
    "the group-by modes": 'Tag="tag"',
    "the average aggregate": 'Average="average"',
}


def ui_bundle() -> str:
    build = Path(mlflow.__file__).parent / "server" / "js" / "build" / "static" / "js"
    files = sorted(build.glob("*.js"))
    assert files, f"no UI bundle under {build}"
    return "\n".join(f.read_text(encoding="utf-8", errors="replace") for f in files)


def test_ui_bundle_still_has_what_the_links_use() -> None:
    bundle = ui_bundle()
    missing = [what for what, text in BUNDLE_FACTS.items() if text not in bundle]
    assert not missing, f"MLflow {mlflow.__version__}'s UI bundle lacks: {missing}"


def test_ui_bundle_rules_the_links_rely_on() -> None:
    bundle = ui_bundle()
    # Nesting: nestChildren = (no sort key and no filter) or sort key == DATE ("attributes.start_time"),
    # so the sort by p lists the seed runs flat (minified: useMemo(()=>!O&&!P||O===d.T8.DATE,[O,P])).
    assert re.search(r"\(\)=>!(\w+)&&!(\w+)\|\|\1===\w+\.\w+\.DATE,\[\1,\2\]", bundle), "the nesting rule changed"
    assert 'DATE:"attributes.start_time"' in bundle
    # The charts' default run limit, which the saved view lifts with SHOW_ALL.
    assert re.search(r"runsHiddenMode:\w+\.FIRST_10_RUNS,", bundle), "the charts' default run limit changed"


def test_the_doc_shows_what_the_code_makes() -> None:
    doc = (Path(__file__).resolve().parents[1] / "docs" / "mlflow_ui.md").read_text()
    assert runs_link(UI, "1") in doc  # the demo study's link, as the study prints it
    assert CHARTS_FILTER in doc
    for image in re.findall(r"\]\((images/[^)]+)\)", doc):
        assert (Path(__file__).resolve().parents[1] / "docs" / image).is_file(), image
