"""The trace viewer's routes: the page and its three files, their headers, and nothing else.

What the page shows is tested in a real browser (tests/e2e/test_ui_browser.py); here, what
a real `lgrl-planner serve` on loopback hands out, and the rule that keeps trace text out of
markup.
"""

from __future__ import annotations

import re
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest

from lgrl_planner import ui


@pytest.fixture(scope="module")
def client(planner: Any) -> Iterator[httpx.Client]:
    with planner.client() as c:
        yield c


def test_page_links_only_files_the_router_serves(client: httpx.Client) -> None:
    response = client.get("/ui")
    assert response.status_code == 200
    assert response.headers["content-type"] == "text/html; charset=utf-8"
    linked = set(re.findall(r'(?:src|href)="/ui/static/([^"]+)"', response.text))
    assert linked == set(ui.STATIC_FILES)
    for name in linked:
        assert client.get(f"/ui/static/{name}").status_code == 200


@pytest.mark.parametrize(
    ("name", "media_type"),
    [
        ("app.js", "text/javascript; charset=utf-8"),
        ("world.js", "text/javascript; charset=utf-8"),
        ("style.css", "text/css; charset=utf-8"),
    ],
)
def test_static_files_and_their_types(client: httpx.Client, name: str, media_type: str) -> None:
    response = client.get(f"/ui/static/{name}")
    assert response.status_code == 200
    assert response.headers["content-type"] == media_type
    assert response.content == (ui.STATIC_DIR / name).read_bytes()


@pytest.mark.parametrize("path", ["/ui", "/ui/static/app.js"])
def test_security_headers(client: httpx.Client, path: str) -> None:
    headers = client.get(path).headers
    csp = headers["content-security-policy"]
    # no inline script can run, even if markup got into the page
    assert "script-src 'self'" in csp and "unsafe-inline" not in csp
    assert headers["x-content-type-options"] == "nosniff"


@pytest.mark.parametrize(
    "name",
    ["index.html", "../ui.py", "..%2Fui.py", "%2e%2e%2fsettings.py", "app.js.map", "", "APP.JS"],
)
def test_nothing_outside_the_file_table(client: httpx.Client, name: str) -> None:
    response = client.get(f"/ui/static/{name}")
    assert response.status_code == 404
    assert "from __future__" not in response.text  # no file content leaks into the error


def test_trailing_slash_redirects_to_the_page(client: httpx.Client) -> None:
    response = client.get("/ui/", follow_redirects=False)
    assert response.status_code == 308
    assert response.headers["location"] == "/ui"


@pytest.mark.parametrize("script", ["app.js", "world.js"])
def test_script_never_writes_markup(script: str) -> None:
    # The escaping rule: trace text reaches the page through textContent / text nodes only.
    source = (ui.STATIC_DIR / script).read_text()
    code = "\n".join(line for line in source.splitlines() if not line.lstrip().startswith("//"))
    for sink in ("innerHTML", "outerHTML", "insertAdjacentHTML", "document.write", "eval(", "new Function"):
        assert sink not in code, f"{script} uses {sink}"


def test_package_data_ships_the_static_files() -> None:
    pyproject = (Path(ui.__file__).parents[1] / "pyproject.toml").read_text()
    assert 'lgrl_planner = ["static/*"]' in pyproject
    assert {p.name for p in ui.STATIC_DIR.iterdir()} >= {"index.html", *ui.STATIC_FILES}


def test_viewer_page_open_but_data_guarded_with_tokens(start_planner: Any) -> None:
    # The page and its files hold no trace data, so they load without a token (the user pastes
    # one into the page); every /v1 call the page makes still needs it.
    server = start_planner(env={"LGRL_PLANNER_AUTH_TOKENS": "s3cret-token"})
    with server.client() as c:
        assert c.get("/ui").status_code == 200
        assert c.get("/ui/static/app.js").status_code == 200
        assert c.get("/ui/static/nope.js").status_code == 401  # only the viewer's own files are open
        assert c.get("/v1/runs").status_code == 401
        assert c.get("/v1/runs", headers={"Authorization": "Bearer s3cret-token"}).status_code == 200
