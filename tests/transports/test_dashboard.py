"""The dashboard at GET / in a real headless Chromium (Playwright) against a real service.

Auth is on, so the page also shows how a missing token surfaces and how the token it keeps in
sessionStorage reaches the API. Screenshots go to artifacts/test-screenshots/.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import httpx
import pytest

from trajgen.engine.planner import Planner, Variant

from .harness import TEST_BUCKETS, ServiceThread, make_settings

CHROMIUM = Path("/usr/bin/chromium")
# Debian's chromium, not a downloaded one (`playwright install` needs the internet).
CHROMIUM_ARGS = ["--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                 "--disable-background-networking", "--disable-component-update", "--disable-sync"]
SCREENSHOTS = Path(__file__).resolve().parents[2] / "artifacts" / "test-screenshots"
TOKEN = "dashboard-token"
GENERATE = "/v1/trajectories:generate"
LATTICE_GOALS = 7 * 5  # the page's default fan: 7 y values x 5 headings at x = 5 m

pytestmark = [
    pytest.mark.timeout(120),
    pytest.mark.skipif(not CHROMIUM.exists(), reason="needs Debian's chromium at /usr/bin/chromium "
                                                     "(apt-get install chromium)"),
]
sync_api = pytest.importorskip("playwright.sync_api",
                               reason="needs the playwright Python package (pip install playwright)")
expect = sync_api.expect
expect.set_options(timeout=15_000)  # the 2-core machine is shared: be patient, not flaky

# Pixels of the canvas close to the feasible or infeasible stroke colour (the page's CSS vars).
COUNT_TRAJECTORY_PIXELS = """(canvas) => {
  const css = getComputedStyle(document.documentElement);
  const rgb = (name) => css.getPropertyValue(name).trim().match(/[0-9a-f]{2}/gi).map((h) => parseInt(h, 16));
  const colours = [rgb("--feasible"), rgb("--infeasible")];
  const { data } = canvas.getContext("2d").getImageData(0, 0, canvas.width, canvas.height);
  let n = 0;
  for (let i = 0; i < data.length; i += 4) {
    if (colours.some((c) => Math.abs(data[i] - c[0]) + Math.abs(data[i + 1] - c[1])
                            + Math.abs(data[i + 2] - c[2]) < 60 && data[i + 3] > 200)) n += 1;
  }
  return n;
}"""


@pytest.fixture(scope="module")
def service():
    planner = Planner.load(buckets=TEST_BUCKETS)
    running = ServiceThread(make_settings(api_token=TOKEN), planner, grpc=False,
                            warmup_variants=(Variant(),)).start()  # the lattice's variant
    running.wait_ready()
    # The dragged goal's variant (one row, 100 states, Jacobians) compiles on first use: do it
    # here, with the page's own body, so no browser wait includes a compile.
    body = {"goals": [{"x": 6.0, "y": 2.0, "theta": 0.4}], "jacobians": True, "num_samples": 100,
            "vehicle": {"wheelbase": 0.33, "max_steering_angle": 0.4189}, "timeout_ms": 60_000}
    warm = httpx.post(running.url + GENERATE, json=body, timeout=90,
                      headers={"Authorization": f"Bearer {TOKEN}"})
    assert warm.status_code == 200, warm.text
    yield running
    running.stop()


@pytest.fixture(scope="module")
def browser():
    with sync_api.sync_playwright() as p:
        launched = p.chromium.launch(executable_path=str(CHROMIUM), args=CHROMIUM_ARGS)
        yield launched
        launched.close()


def _open(browser, *, token: str | None):
    """A fresh browser context and page; `errors` collects uncaught page exceptions."""
    context = browser.new_context(viewport={"width": 1440, "height": 1000})
    if token is not None:
        context.add_init_script(f"sessionStorage.setItem('trajgen.token', {json.dumps(token)})")
    page = context.new_page()
    page.set_default_timeout(20_000)
    errors: list[str] = []
    page.on("pageerror", lambda exc: errors.append(str(exc)))
    return context, page, errors


@pytest.fixture
def page(browser, service):
    """A page with the token already in sessionStorage, loaded and showing its first plan."""
    context, page, errors = _open(browser, token=TOKEN)
    page.goto(service.url + "/")
    expect(page.locator("body")).to_have_attribute("data-ready", "1")
    expect(page.locator("#plan")).to_have_attribute("data-drawn", "1")
    yield page
    context.close()
    assert errors == [], "uncaught exceptions in the page"


def _is_generate(request) -> bool:
    return request.method == "POST" and request.url.endswith(GENERATE)


def _idle(page) -> None:
    expect(page.locator("#status")).not_to_have_class(re.compile("busy"))


def test_static_files_are_open_and_the_api_is_not(service):
    assert "trajgen dashboard" in httpx.get(service.url + "/").text
    assert httpx.get(service.url + "/static/app.js").headers["content-type"].startswith(
        ("text/javascript", "application/javascript"))
    assert httpx.get(service.url + "/v1/model").status_code == 401
    # the open prefix reaches only StaticFiles, which stays in its directory (%2e: httpx would
    # resolve a literal "..", the server decodes this one)
    assert httpx.get(service.url + "/static/%2e%2e/v1/model").status_code == 404
    assert httpx.get(service.url + "/static/%2e%2e/rest.py").status_code == 404


def test_page_shows_a_missing_token_then_keeps_the_given_one(browser, service):
    context, page, errors = _open(browser, token=None)
    with page.expect_response(lambda r: r.url.endswith("/v1/model")) as first:
        page.goto(service.url + "/")
    assert first.value.status == 401
    error = page.locator("#error")
    expect(error).to_be_visible()
    expect(error).to_contain_text("401 Unauthenticated")
    expect(error).to_contain_text("bearer token")

    page.fill("#token", TOKEN)
    with page.expect_response(lambda r: r.url.endswith("/v1/model")) as second:
        page.click("#auth button")
    assert second.value.status == 200
    assert second.value.request.headers["authorization"] == f"Bearer {TOKEN}"
    expect(error).to_be_hidden()
    expect(page.locator("body")).to_have_attribute("data-ready", "1")

    page.reload()  # the token survives in sessionStorage
    expect(page.locator("body")).to_have_attribute("data-ready", "1")
    expect(page.locator("#token")).to_have_value(TOKEN)
    context.close()
    assert errors == [], "uncaught exceptions in the page"


def test_limits_come_from_the_model_endpoint(page, service):
    limits = httpx.get(service.url + "/v1/model",
                       headers={"Authorization": f"Bearer {TOKEN}"}).json()["limits"]
    assert float(page.get_attribute("#goal-theta", "max")) == pytest.approx(
        limits["max_goal_theta_rad"])
    assert float(page.get_attribute("#goal-x", "max")) == limits["max_goal_xy_m"]
    options = page.locator("#refine-steps option")
    expect(options).to_have_count(limits["max_refine_steps"] + 1)
    assert float(page.input_value("#vehicle-wheelbase")) == pytest.approx(0.33)


def test_drag_requests_and_draws_a_trajectory(page):
    canvas = page.locator("#plan")
    before = canvas.evaluate("(c) => c.toDataURL()")
    box = canvas.bounding_box()
    assert box is not None
    start = (box["x"] + 0.62 * box["width"], box["y"] + 0.30 * box["height"])
    end = (box["x"] + 0.52 * box["width"], box["y"] + 0.72 * box["height"])
    with page.expect_request(_is_generate) as sent:
        page.mouse.move(*start)
        page.mouse.down()
        page.mouse.move(*end, steps=8)
        page.mouse.up()
    body = sent.value.post_data_json
    assert body["jacobians"] is True and body["num_samples"] == 100
    assert body["vehicle"] == {"wheelbase": 0.33, "max_steering_angle": 0.4189}
    _idle(page)

    goal = {k: float(page.input_value(f"#goal-{k}")) for k in ("x", "y")}
    assert goal["y"] < 0  # dragged below the x axis
    with page.expect_response(lambda r: _is_generate(r.request)) as answer:
        page.fill("#goal-theta", "-0.3")  # one more request, whose goal we know exactly
    assert answer.value.ok
    sent_goal = answer.value.request.post_data_json["goals"][0]
    assert sent_goal["x"] == pytest.approx(goal["x"]) and sent_goal["y"] == pytest.approx(goal["y"])
    trajectory = answer.value.json()["trajectories"][0]
    assert len(trajectory["jacobians"]["states"]) == 100
    _idle(page)

    expect(canvas).to_have_attribute("data-drawn", "1")
    assert canvas.evaluate("(c) => c.toDataURL()") != before
    assert canvas.evaluate(COUNT_TRAJECTORY_PIXELS) > 100
    expect(page.locator("#r-feasible")).to_have_text(re.compile(r"^(yes|no) "))
    expect(page.locator("#r-error")).to_contain_text("mm")
    expect(page.locator("#jac-table tbody tr")).to_have_count(5)


def test_lattice_draws_every_goal_from_one_request(page):
    sent = []
    page.on("request", lambda r: sent.append(r) if _is_generate(r) else None)
    with page.expect_response(lambda r: _is_generate(r.request)) as answer:
        page.click("#lattice-draw")
    assert answer.value.ok
    expect(page.locator("#plan")).to_have_attribute("data-lattice-drawn", str(LATTICE_GOALS))
    assert len(sent) == 1
    goals = sent[0].post_data_json["goals"]
    assert len(goals) == LATTICE_GOALS and {g["x"] for g in goals} == {5.0}
    assert len({(g["y"], g["theta"]) for g in goals}) == LATTICE_GOALS
    expect(page.locator("#lattice-info")).to_contain_text(f"{LATTICE_GOALS} goals in one request")
    # the metrics panel has counted the requests so far (polled every 2 s)
    expect(page.locator("#m-total")).to_have_text(re.compile(r"^[1-9]\d*$"), timeout=10_000)
    expect(page.locator("#m-p50")).to_have_text(re.compile(r"^\d+\.\d+$"))
    expect(page.locator("#m-rate")).to_have_text(re.compile(r"^\d+\.\d$"))
    expect(page.locator("#m-rows")).to_have_text(re.compile(r"^\d+\.\d$"))
    SCREENSHOTS.mkdir(parents=True, exist_ok=True)
    page.screenshot(path=str(SCREENSHOTS / "dashboard.png"), full_page=True)


def test_errors_are_shown_with_their_field(page):
    error = page.locator("#error")
    with page.expect_response(lambda r: _is_generate(r.request)) as answer:
        page.fill("#goal-theta", "4")  # beyond the limit of pi
    assert answer.value.status == 400
    expect(error).to_be_visible()
    expect(error).to_contain_text("400 Invalid request")
    expect(page.locator("#error-field")).to_have_text("field: goals[0].theta")
    SCREENSHOTS.mkdir(parents=True, exist_ok=True)
    page.screenshot(path=str(SCREENSHOTS / "dashboard-error.png"))

    with page.expect_response(lambda r: _is_generate(r.request)) as answer:
        page.fill("#goal-theta", "0.2")
    assert answer.value.ok
    expect(error).to_be_hidden()

    with page.expect_response(lambda r: _is_generate(r.request)):
        page.fill("#vehicle-wheelbase", "0")
    expect(page.locator("#error-field")).to_have_text("field: vehicle.wheelbase")

    page.route("**" + GENERATE, lambda route: route.abort())  # the network fails
    page.fill("#vehicle-wheelbase", "0.33")
    expect(error).to_contain_text("Network error")

