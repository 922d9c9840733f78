"""The dashboard's goal selection and speed-profile panels in headless Chromium (Playwright)
against a real service: a reference line and obstacles drawn on the plan, one POST
/v1/goals:optimize, its cost history drawn; a speed profile's controls plotted.

Browser, page and helpers come from test_dashboard.py; this module's own `service` warms up the
variants these tests use, so no browser wait includes a compile.
"""

from __future__ import annotations

import re
import statistics
from concurrent.futures import ThreadPoolExecutor

import httpx
import pytest

from trajgen.engine.planner import Planner, Variant

from .harness import ServiceThread, make_settings
from .test_dashboard import (  # noqa: F401  (browser, page: fixtures used by name)
    GENERATE,
    SCREENSHOTS,
    TOKEN,
    browser,
    expect,
    page,
    pytestmark,
)

OPTIMIZE = "/v1/goals:optimize"
VEHICLE = {"wheelbase": 0.33, "max_steering_angle": 0.4189}
# The scenario, in metres: a reference line bending left, an obstacle on it, one off it.
LINE = [(0.0, 0.0), (3.0, 0.5), (6.0, 1.5), (9.0, 1.5)]
DRAGGED_OBSTACLE = (4.5, 1.0, 0.6)      # centre and the radius dragged out
CLICKED_OBSTACLE = (7.5, -1.0)          # shift-click: the radius field's value
RADIUS_FIELD = 0.5
FAN = {"#lat-x": "5", "#lat-y0": "-2", "#lat-y1": "2", "#lat-ny": "4", "#lat-t0": "-0.4",
       "#lat-t1": "0.4", "#lat-nt": "2"}
FAN_GOALS = 8                           # the largest bucket of this module's service
# Every variant compiles each bucket: without the harness's 64 the warm-ups take half the time.
BUCKETS = (1, FAN_GOALS)
PROFILE = {"kind": "trapezoidal", "v0": 0, "vf": 0, "a_max": 2, "v_max": 3}

# Pixels of `canvas` within a small distance of the page's CSS colour `name` (opaque enough).
COUNT_COLOUR_PIXELS = """(canvas, name) => {
  const hex = getComputedStyle(document.documentElement).getPropertyValue(name).trim();
  const c = hex.match(/[0-9a-f]{2}/gi).map((h) => parseInt(h, 16));
  const { data } = canvas.getContext("2d").getImageData(0, 0, canvas.width, canvas.height);
  let n = 0;
  for (let i = 0; i < data.length; i += 4) {
    if (Math.abs(data[i] - c[0]) + Math.abs(data[i + 1] - c[1]) + Math.abs(data[i + 2] - c[2]) < 60
        && data[i + 3] > 200) n += 1;
  }
  return n;
}"""


def _post(url: str, path: str, body: dict) -> None:
    answer = httpx.post(url + path, json=body, timeout=120,
                        headers={"Authorization": f"Bearer {TOKEN}"})
    assert answer.status_code == 200, answer.text


@pytest.fixture(scope="module")
def service():
    planner = Planner.load(buckets=BUCKETS)
    running = ServiceThread(make_settings(api_token=TOKEN), planner, grpc=False,
                            warmup_variants=(Variant(),)).start()  # the lattice's and the fan's
    running.wait_ready()
    goal = {"x": 6.0, "y": 2.0, "theta": 0.4}
    drag = {"goals": [goal], "jacobians": True, "num_samples": 100, "vehicle": VEHICLE,
            "timeout_ms": 60_000}  # the page's first plan
    profiled = {**drag, "jacobians": False, "speed_profile": PROFILE,
                "vehicle": {**VEHICLE, "max_steering_rate": 1.0, "max_lateral_accel": 4.0}}
    # The optimiser compiles one step per (goal, polyline, obstacle) bucket: these shapes.
    optimize = {"goals": [goal] * FAN_GOALS, "num_samples": 100, "refine_steps": 0,
                "vehicle": VEHICLE, "steps": 1, "step_size": 0.1, "timeout_ms": 60_000,
                "cost": {"tracking": {"polyline": [{"x": 0, "y": 0}, {"x": 1, "y": 0}]},
                         "obstacles": {"circles": [{"x": 3, "y": 3, "radius": 0.5}]},
                         "smoothness": {"curvature_weight": 0.1},
                         "preferred_goal": {"x": 1, "y": 0}}}
    # Generate variants compile one at a time on the engine's thread, the optimiser on its own:
    # run the three together.
    with ThreadPoolExecutor(3) as pool:
        jobs = [pool.submit(_post, running.url, GENERATE, drag),
                pool.submit(_post, running.url, GENERATE, profiled),
                pool.submit(_post, running.url, OPTIMIZE, optimize)]
        for job in jobs:
            job.result()
    yield running
    running.stop()


def _is(path: str):
    return lambda request: request.method == "POST" and request.url.endswith(path)


def _flat(points) -> list[float]:
    return [v for point in points for v in point]


def _to_px(canvas, x: float, y: float) -> tuple[float, float]:
    """World (x, y) metres -> CSS pixels in the plan, through the transform the page publishes."""
    ox, oy = (float(v) for v in canvas.get_attribute("data-origin").split(","))
    scale = float(canvas.get_attribute("data-scale"))
    return ox + x * scale, oy - y * scale


def _click_at(page, x: float, y: float, *, shift: bool = False) -> None:
    canvas = page.locator("#plan")
    px, py = _to_px(canvas, x, y)
    canvas.click(position={"x": px, "y": py}, modifiers=["Shift"] if shift else [])


def _drag_circle(page, x: float, y: float, radius: float) -> None:
    canvas = page.locator("#plan")
    box = canvas.bounding_box()
    assert box is not None
    px, py = _to_px(canvas, x, y)
    scale = float(canvas.get_attribute("data-scale"))
    page.mouse.move(box["x"] + px, box["y"] + py)  # (the plan is in view: see _draw_scenario)
    page.mouse.down()
    page.mouse.move(box["x"] + px + radius * scale, box["y"] + py, steps=6)
    page.mouse.up()


def _draw_scenario(page) -> None:
    page.fill("#opt-radius", str(RADIUS_FIELD))
    for selector, value in FAN.items():
        page.fill(selector, value)
    page.click("#opt-mode [data-mode=line]")           # the plan's toolbar: the plan is in view
    expect(page.locator("#plan")).to_have_attribute("data-mode", "line")
    for x, y in LINE:
        _click_at(page, x, y)
    _click_at(page, *CLICKED_OBSTACLE, shift=True)      # shift-click: an obstacle, not a point
    page.click("#opt-mode [data-mode=obstacle]")
    _drag_circle(page, *DRAGGED_OBSTACLE)


def test_goal_selection_draws_and_optimises_in_one_request(page):
    plan = page.locator("#plan")
    reference_before = plan.evaluate(COUNT_COLOUR_PIXELS, "--reference")
    _draw_scenario(page)
    expect(plan).to_have_attribute("data-polyline", str(len(LINE)))
    expect(plan).to_have_attribute("data-obstacles", "2")
    assert plan.evaluate(COUNT_COLOUR_PIXELS, "--reference") > reference_before + 300
    assert plan.evaluate(COUNT_COLOUR_PIXELS, "--obstacle") > 100

    sent = []
    page.on("request", lambda r: sent.append(r) if _is(OPTIMIZE)(r) else None)
    with page.expect_response(lambda r: _is(OPTIMIZE)(r.request)) as answer:
        page.click("#opt-run")              # seeds the fan (one generate), then optimises
    assert answer.value.ok, answer.value.text()
    cost_plot = page.locator("#cost-history")
    expect(cost_plot).to_have_attribute("data-drawn", "1")
    assert len(sent) == 1

    body = answer.value.request.post_data_json
    # clicks land within a pixel (rounded to cm) of the world points aimed at
    assert _flat((p["x"], p["y"]) for p in body["cost"]["tracking"]["polyline"]) == pytest.approx(
        _flat(LINE), abs=0.011)
    circles = body["cost"]["obstacles"]["circles"]
    assert _flat((c["x"], c["y"]) for c in circles) == pytest.approx(
        _flat([CLICKED_OBSTACLE, DRAGGED_OBSTACLE[:2]]), abs=0.011)
    assert circles[0]["radius"] == RADIUS_FIELD
    assert circles[1]["radius"] == pytest.approx(DRAGGED_OBSTACLE[2], abs=0.02)
    preferred = body["cost"]["preferred_goal"]  # the line's end, heading along its last segment
    assert (preferred["x"], preferred["y"], preferred["theta"]) == pytest.approx((9, 1.5, 0), abs=0.011)
    assert preferred["weight"] == 0.2
    assert len(body["goals"]) == FAN_GOALS and {g["x"] for g in body["goals"]} == {5.0}
    assert body["steps"] == 30 and "speed_profile" not in body

    res = answer.value.json()
    first, final = statistics.fmean(res["cost_history"][0]), statistics.fmean(res["final_cost"])
    assert final < first
    assert float(cost_plot.get_attribute("data-cost-first")) == pytest.approx(first, rel=1e-6)
    assert float(cost_plot.get_attribute("data-cost-final")) == pytest.approx(final, rel=1e-6)
    assert int(cost_plot.get_attribute("data-steps")) == res["steps"]
    assert cost_plot.evaluate(COUNT_COLOUR_PIXELS, "--accent") > 100
    expect(plan).to_have_attribute("data-candidates", str(FAN_GOALS))
    expect(page.locator("#cost-info")).to_contain_text(f"{FAN_GOALS} candidates")
    expect(page.locator("#error")).to_be_hidden()
    SCREENSHOTS.mkdir(parents=True, exist_ok=True)
    page.screenshot(path=str(SCREENSHOTS / "dashboard-optimize.png"), full_page=True)

    # in goal mode a click on an optimised goal picks it for the controls panel (none here: no
    # speed profile) instead of moving the dragged goal
    page.click("#opt-mode [data-mode=goal]")
    best = res["best_index"]
    _click_at(page, res["goals"][best]["x"], res["goals"][best]["y"])
    expect(page.locator("#ctl-info")).to_have_text(
        f"candidate {best + 1} (lowest cost): no controls (enable a speed profile)")
    assert float(page.input_value("#goal-x")) == 6.0  # the dragged goal stayed


def test_an_invalid_weight_is_shown_with_its_field(page):
    page.click("#opt-mode [data-mode=line]")
    for x, y in LINE[:2]:
        _click_at(page, x, y)
    page.fill("#w-tracking", "-1")
    with page.expect_response(lambda r: _is(OPTIMIZE)(r.request)) as answer:
        page.click("#opt-run")
    assert answer.value.status == 400
    expect(page.locator("#error")).to_contain_text("400 Invalid request")
    expect(page.locator("#error-field")).to_have_text("field: cost.tracking.weight")
    expect(page.locator("#cost-history")).to_have_attribute("data-drawn", "0")


def test_a_speed_profile_plots_the_controls_and_marks_the_violation(page):
    with page.expect_response(lambda r: _is(GENERATE)(r.request)):
        page.uncheck("#jacobians")          # the warmed-up profile variant has no Jacobians
    page.fill("#sp-max_steering_rate", "1")
    page.fill("#sp-max_lateral_accel", "0.5")  # low enough to be exceeded on the default goal
    with page.expect_response(lambda r: _is(GENERATE)(r.request)) as answer:
        page.check("#sp-on")
    assert answer.value.ok, answer.value.text()
    body = answer.value.request.post_data_json
    assert body["speed_profile"] == PROFILE
    assert body["vehicle"] == {**VEHICLE, "max_steering_rate": 1, "max_lateral_accel": 0.5}
    trajectory = answer.value.json()["trajectories"][0]
    assert len(trajectory["controls"]["v"]) == 100
    assert trajectory["limit_violated"] == "lateral_accel"

    card = page.locator("#controls-card")
    expect(card).to_have_attribute("data-drawn", "1")
    expect(card).to_have_attribute("data-violation", "lateral_accel")
    expect(page.locator("#ctl-info")).to_contain_text("lateral acceleration exceeded at s =")
    expect(page.locator("#r-profile")).to_have_text(re.compile(r"^lateral acceleration exceeded"))
    violation = float(page.get_attribute("#plan", "data-violation"))
    assert violation == pytest.approx(trajectory["violation_arc_length"], abs=1e-3)
    for canvas, colour in (("#ctl-v", "--accent"), ("#ctl-delta", "--jac-kappa0"),
                           ("#ctl-rate", "--jac-kappa_f")):
        assert page.locator(canvas).evaluate(COUNT_COLOUR_PIXELS, colour) > 100, canvas
    assert page.locator("#ctl-lat").evaluate(COUNT_COLOUR_PIXELS, "--infeasible") > 10

    before = page.locator("#ctl-v").evaluate("(c) => c.toDataURL()")
    page.select_option("#ctl-axis", "t")    # v(t) instead of v(s): no request, a new drawing
    page.wait_for_function("(old) => document.querySelector('#ctl-v').toDataURL() !== old", arg=before)
    SCREENSHOTS.mkdir(parents=True, exist_ok=True)
    page.screenshot(path=str(SCREENSHOTS / "dashboard-controls.png"), full_page=True)
