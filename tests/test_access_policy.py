"""The access policy as pure logic: which requests reach the console (console/access.py).

Every rule of the module docstring, decided on the facts of a request alone: the Host
allow-list (DNS rebinding), the Origin / Referer check on changes and WebSockets (a web
page of another site), the operator token (on loopback and beyond), and the CLI's token
choices. The same decisions run in both servers (tests/test_attacks.py drives them).
"""

from __future__ import annotations

import socket

import pytest

from console.access import (
    OPEN_WRITES,
    AccessError,
    AccessPolicy,
    RequestFacts,
    serve_token,
)

TOKEN = "lab-token-0123456789abcdef"
API, VISER = 8000, 8080


def loopback(token: str | None = TOKEN, **kw) -> AccessPolicy:
    return AccessPolicy.for_serve("127.0.0.1", token, ports=(API, VISER), **kw)


def http(method: str, path: str, host: str | None = f"127.0.0.1:{API}", **kw) -> RequestFacts:
    return RequestFacts("http", method, path, host, **kw)


def ws(path: str = "/", host: str | None = f"127.0.0.1:{VISER}", **kw) -> RequestFacts:
    return RequestFacts("websocket", "GET", path, host, **kw)


# -- Host ---------------------------------------------------------------------------------------


@pytest.mark.parametrize("host", ["127.0.0.1:8000", "localhost:8000", "LOCALHOST", "[::1]:8080", "::1",
                                  "127.0.1.1:8000", "127.0.0.1"])
def test_loopback_names_reach_a_loopback_console(host: str) -> None:
    assert loopback().decide(http("GET", "/api/state", host)).allowed


@pytest.mark.parametrize("host", ["evil.example", "evil.example:8000", "127.0.0.1.evil.example:8000",
                                  "localhost.evil.example", "10.0.0.7:8000", "", None])
def test_any_other_host_is_refused_reads_included(host: str | None) -> None:
    """A DNS-rebinding page reaches 127.0.0.1 under its own name: it gets nothing, not even a read."""
    for facts in (http("GET", "/api/state", host), http("GET", "/", host), http("POST", "/api/estop", host),
                  ws("/api/telemetry", host)):
        decision = loopback().decide(facts)
        assert decision.status == 403 and "--allow-host" in decision.detail


def test_the_host_given_and_the_names_added_are_accepted() -> None:
    policy = AccessPolicy.for_serve("192.168.1.20", TOKEN, allow_hosts=["lab-pc.local", "Arm-Lab:8000"],
                                    ports=(API,))
    for host in ("192.168.1.20:8000", "lab-pc.local:8000", "arm-lab", "localhost:8000"):
        assert policy.decide(http("GET", "/api/health", host)).allowed, host
    assert policy.decide(http("GET", "/api/health", "lab-pc.evil.example")).status == 403
    with pytest.raises(AccessError, match="not a host name"):
        AccessPolicy.for_serve("127.0.0.1", None, allow_hosts=[":8000"])


def test_a_wildcard_host_accepts_this_computers_own_name() -> None:
    policy = AccessPolicy.for_serve("0.0.0.0", TOKEN, ports=(API,))
    assert not policy.loopback
    assert policy.decide(http("GET", "/api/health", f"{socket.gethostname()}:8000")).allowed
    assert policy.decide(http("GET", "/api/health", "evil.example:8000")).status == 403


# -- Origin ---------------------------------------------------------------------------------------


@pytest.mark.parametrize("method, path", [("POST", "/api/estop/clear"), ("POST", "/api/goal/demos/pick-and-place"),
                                          ("POST", "/api/reset"), ("PUT", "/api/payload"), ("PATCH", "/api/gains"),
                                          ("DELETE", "/api/goal"), ("POST", "/api/estop")])
def test_a_change_from_another_sites_page_is_refused_even_with_the_token(method: str, path: str) -> None:
    """What fetch(url, {method: "POST", mode: "no-cors"}) sends: a foreign Origin and no body;
    a logged-in operator's browser would add nothing else (the token is not a cookie)."""
    policy = loopback()
    for headers in ({"origin": "http://evil.example"}, {"origin": "null"}, {"origin": "http://localhost:3000"},
                    {"referer": "http://evil.example/page.html"}, {"origin": "file://"}):
        decision = policy.decide(http(method, path, token=TOKEN, **headers))
        assert decision.status == 403 and "another site" in decision.detail, headers
    assert policy.decide(http(method, path, token=TOKEN, origin=f"http://127.0.0.1:{API}")).allowed
    assert policy.decide(http(method, path, token=TOKEN, referer=f"http://localhost:{API}/")).allowed
    assert policy.decide(http(method, path, token=TOKEN)).allowed  # curl, a script: no Origin, no Referer


def test_the_origin_is_judged_before_the_referer_and_on_every_websocket() -> None:
    policy = loopback(token=None)
    own = f"http://127.0.0.1:{VISER}"
    assert policy.decide(http("POST", "/api/reset", origin=own, referer="http://evil.example/")).allowed
    assert policy.decide(http("POST", "/api/reset", origin="http://evil.example", referer=own)).status == 403
    assert policy.decide(ws(origin="http://evil.example")).status == 403
    assert policy.decide(ws("/api/telemetry", origin="https://evil.example")).status == 403
    assert policy.decide(ws(origin=own)).allowed
    assert policy.decide(ws()).allowed
    # reads from another site's page are not refused by Origin: the browser keeps their answers from it
    assert policy.decide(http("GET", "/api/state", origin="http://evil.example")).allowed


# -- the token ----------------------------------------------------------------------------------


def test_on_loopback_reads_are_open_and_changes_need_the_token() -> None:
    policy = loopback()
    assert policy.decide(http("GET", "/api/state")).allowed
    assert policy.decide(ws("/api/telemetry")).allowed
    refused = policy.decide(http("POST", "/api/estop/clear"))
    assert refused.status == 401 and "no operator token" in refused.detail
    assert policy.decide(http("POST", "/api/estop/clear", token="wrong-token-0123456789")).status == 401
    assert policy.decide(http("POST", "/api/estop/clear", token=TOKEN)).allowed
    for method, path in OPEN_WRITES:
        assert policy.decide(http(method, path)).allowed  # stopping is never locked


def test_a_viser_handshake_with_the_token_is_an_operators() -> None:
    policy = loopback()
    assert policy.decide(ws(token=TOKEN)).operator
    tab = policy.decide(ws())
    assert tab.allowed and not tab.operator  # view-only until it types the token
    assert policy.decide(ws(token="not-the-token-0123456")).status == 401
    assert loopback(token=None).decide(ws()).operator  # no token: every tab may change everything


def test_beyond_loopback_every_api_read_needs_the_token_but_health() -> None:
    policy = AccessPolicy.for_serve("0.0.0.0", TOKEN, allow_hosts=["lab-pc"], ports=(API, VISER))
    host = "lab-pc:8000"
    for path in ("/api/state", "/api/gains", "/api/recordings", "/api/loop"):
        assert policy.decide(http("GET", path, host)).status == 401, path
        assert policy.decide(http("GET", path, host, token=TOKEN)).allowed
    assert policy.decide(ws("/api/telemetry", host)).status == 401
    assert policy.decide(ws("/", "lab-pc:8080")).status == 401  # viser too: the scene is a read
    assert policy.decide(ws("/api/telemetry", host, token=TOKEN)).allowed
    for path in ("/api/health", "/", "/web/app.js", "/docs", "/openapi.json"):  # static pages, the health probe
        assert policy.decide(http("GET", path, host)).allowed, path


def test_facts_carry_the_token_from_a_header_a_bearer_or_the_query() -> None:
    base = [("Host", "127.0.0.1:8000")]
    assert RequestFacts.from_headers("http", "post", "/api/reset", base + [("X-Softarm-Token", TOKEN)]).token == TOKEN
    assert RequestFacts.from_headers("http", "POST", "/x", base + [("Authorization", f"Bearer {TOKEN}")]).token == TOKEN
    facts = RequestFacts.from_headers("websocket", "GET", f"/?token={TOKEN}&x=1", base + [("Origin", "http://a")])
    assert (facts.token, facts.path, facts.origin, facts.host) == (TOKEN, "/", "http://a", "127.0.0.1:8000")
    assert RequestFacts.from_headers("http", "GET", "/api/state", base).token is None


# -- softarm serve's token ------------------------------------------------------------------------


def test_serve_makes_a_fresh_token_unless_told_otherwise() -> None:
    first, second = serve_token("127.0.0.1", None), serve_token("127.0.0.1", None)
    assert first != second and len(first) >= 32  # a new one at every start, as a notebook server does
    assert serve_token("127.0.0.1", TOKEN) == TOKEN
    assert serve_token("127.0.0.1", None, no_token=True) is None
    with pytest.raises(AccessError, match="only allowed on loopback"):
        serve_token("0.0.0.0", None, no_token=True)
    with pytest.raises(AccessError, match="contradict"):
        serve_token("127.0.0.1", TOKEN, no_token=True)
    assert serve_token("0.0.0.0", None) is not None  # beyond loopback: never without one
