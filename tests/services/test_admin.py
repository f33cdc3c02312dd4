"""Admin API over a real loopback zenoh session pair: the registry, replies, errors, threads."""

from __future__ import annotations

import asyncio
import threading
import time
from collections.abc import Iterator
from typing import Any

import msgspec
import pytest
import zenoh

from teleopd.ctl.client import AdminCallError, AdminClient, NoDaemon
from teleopd.services.admin.transport import AdminError, AdminService, StreamPublisher
from teleopd.transport.zenoh_link import close_session, loopback_pair, open_session

PREFIX = "teleopd/test"


@pytest.fixture
def loop() -> Iterator[asyncio.AbstractEventLoop]:
    """The daemon's event loop, running in a thread (the test thread plays teleopctl)."""
    lp = asyncio.new_event_loop()
    t = threading.Thread(target=lp.run_forever, name="test-loop", daemon=True)
    t.start()
    yield lp
    lp.call_soon_threadsafe(lp.stop)
    t.join(2.0)
    lp.close()


@pytest.fixture
def pair() -> tuple[Any, Any]:
    return loopback_pair(prefix=PREFIX)


@pytest.fixture
def server(pair: tuple[Any, Any]) -> Iterator[zenoh.Session]:
    s = open_session(pair[0])
    yield s
    assert close_session(s)


@pytest.fixture
def admin(server: zenoh.Session, loop: asyncio.AbstractEventLoop) -> Iterator[AdminService]:
    svc = AdminService(server, PREFIX, loop)
    yield svc
    svc.close()


@pytest.fixture
def client(pair: tuple[Any, Any]) -> Iterator[AdminClient]:
    c = AdminClient(pair[0].listen[0], PREFIX, timeout_s=2.0)
    yield c
    assert c.close()


def call(pair: tuple[Any, Any], name: str, args: dict[str, str] | None = None,
         timeout_s: float = 2.0) -> dict[str, Any]:
    with AdminClient(pair[0].listen[0], PREFIX, timeout_s=timeout_s) as c:
        return c.call(name, args)


class TestRegistry:
    def test_json_round_trip(self, admin: AdminService, client: AdminClient) -> None:
        """A sync handler's mapping comes back as JSON, arguments arrive as strings."""
        admin.register("echo", lambda args: {"args": args, "n": 3, "x": [1.5, 2.5],
                                             "nan": float("nan")})
        reply = client.call("echo", {"mode": "fast", "k": "2"})
        assert {"args": {"mode": "fast", "k": "2"}, "n": 3, "x": [1.5, 2.5], "nan": None} == reply

    def test_async_handler_runs_on_the_loop(self, admin: AdminService, client: AdminClient,
                                            loop: asyncio.AbstractEventLoop) -> None:
        """Handlers run on the daemon's loop thread, not on zenoh's callback thread."""
        seen: list[str] = []

        async def where(_args: dict[str, str]) -> dict[str, str]:
            seen.append(threading.current_thread().name)
            assert asyncio.get_running_loop() is loop
            return {"thread": seen[-1]}

        admin.register("where", where)
        assert {"thread": "test-loop"} == client.call("where")

    def test_selector_parameters_are_arguments(self, admin: AdminService,
                                               server: zenoh.Session) -> None:
        """A plain zenoh get with ?k=v parameters reaches the handler too (zenoh CLI users)."""
        admin.register("echo", lambda args: {"args": args})
        replies = list(server.get(f"{PREFIX}/admin/echo?a=1;b=two", timeout=2.0))
        assert 1 == len(replies)
        assert replies[0].ok is not None
        assert "application/json" == str(replies[0].ok.encoding)
        assert {"args": {"a": "1", "b": "two"}} == msgspec.json.decode(
            replies[0].ok.payload.to_bytes())

    def test_names_are_validated(self, admin: AdminService) -> None:
        """Bad or duplicate names are refused at registration."""
        admin.register("status", lambda a: {})
        with pytest.raises(ValueError):
            admin.register("status", lambda a: {})
        with pytest.raises(ValueError):
            admin.register("Bad/Name", lambda a: {})
        assert ["help", "status"] == admin.names()

    def test_help_lists_requests(self, admin: AdminService, client: AdminClient) -> None:
        """The built-in help request lists every registered name with its description."""
        admin.register("status", lambda a: {}, description="daemon state")
        reply = client.call("help")
        assert "daemon state" == reply["requests"]["status"]
        assert PREFIX == reply["prefix"]


class TestErrors:
    def test_admin_error_is_an_error_reply(self, admin: AdminService,
                                           client: AdminClient) -> None:
        """AdminError becomes reply_err with a JSON {"error": ...} body."""
        def refuse(_a: dict[str, str]) -> dict[str, Any]:
            raise AdminError("arm not homed: run calibrate first")
        admin.register("enable", refuse)
        with pytest.raises(AdminCallError) as err:
            client.call("enable")
        assert "arm not homed: run calibrate first" == err.value.body["error"]

    def test_handler_exception_is_reported(self, admin: AdminService, client: AdminClient) -> None:
        """An unexpected exception is an error reply naming it, and the service keeps serving."""
        admin.register("boom", lambda a: 1 / 0)  # type: ignore[arg-type,return-value]
        admin.register("ok", lambda a: {"ok": True})
        with pytest.raises(AdminCallError) as err:
            client.call("boom")
        assert "ZeroDivisionError" in err.value.body["error"]
        assert {"ok": True} == client.call("ok")

    def test_unknown_request_lists_known(self, admin: AdminService, client: AdminClient) -> None:
        """An unknown name gets an error reply with the known names, not silence."""
        admin.register("status", lambda a: {})
        with pytest.raises(AdminCallError) as err:
            client.call("nope")
        assert ["help", "status"] == err.value.body["known"]
        assert 1 == admin.counters["unknown"]

    def test_non_mapping_result_is_an_error(self, admin: AdminService,
                                            client: AdminClient) -> None:
        """A handler must return a mapping; anything else is an error reply."""
        admin.register("bad", lambda a: [1, 2])  # type: ignore[arg-type,return-value]
        with pytest.raises(AdminCallError) as err:
            client.call("bad")
        assert "not a mapping" in err.value.body["error"]

    def test_slow_handler_times_out(self, server: zenoh.Session, loop: asyncio.AbstractEventLoop,
                                    pair: tuple[Any, Any]) -> None:
        """A handler slower than handler_timeout_s gets an error reply, counted."""
        svc = AdminService(server, PREFIX, loop, handler_timeout_s=0.2)
        try:
            async def slow(_a: dict[str, str]) -> dict[str, Any]:
                await asyncio.sleep(5)
                return {}
            svc.register("slow", slow)
            with pytest.raises(AdminCallError) as err:
                call(pair, "slow")
            assert "no answer within 0.2 s" in err.value.body["error"]
            assert 1 == svc.counters["timeouts"]
        finally:
            svc.close()

    def test_too_many_in_flight_is_busy(self, server: zenoh.Session,
                                        loop: asyncio.AbstractEventLoop,
                                        pair: tuple[Any, Any]) -> None:
        """Beyond max_inflight requests are refused at once with 'busy' (nothing unbounded)."""
        svc = AdminService(server, PREFIX, loop, max_inflight=1)
        release = threading.Event()
        try:
            async def held(_a: dict[str, str]) -> dict[str, Any]:
                while not release.is_set():
                    await asyncio.sleep(0.01)
                return {"done": True}
            svc.register("held", held)
            results: list[Any] = []
            t = threading.Thread(target=lambda: results.append(call(pair, "held")))
            t.start()
            deadline = time.monotonic() + 2.0
            while svc.counters["queries"] < 1 and time.monotonic() < deadline:
                time.sleep(0.01)
            with pytest.raises(AdminCallError) as err:
                call(pair, "held")
            assert err.value.body["error"].startswith("busy")
            release.set()
            t.join(3.0)
            assert [{"done": True}] == results
        finally:
            svc.close()

    def test_stopped_loop_answers_shutting_down(self, server: zenoh.Session,
                                                pair: tuple[Any, Any]) -> None:
        """With the loop closed the callback refuses at once instead of leaving the query open."""
        dead = asyncio.new_event_loop()
        dead.close()
        svc = AdminService(server, PREFIX, dead)
        try:
            with pytest.raises(AdminCallError) as err:
                call(pair, "help")
            assert "shutting down" in err.value.body["error"]
        finally:
            svc.close()

    def test_no_queryable_is_no_daemon(self, server: zenoh.Session, pair: tuple[Any, Any]) -> None:
        """A reachable zenoh peer that serves no admin API counts as no daemon, quickly."""
        t0 = time.monotonic()
        with pytest.raises(NoDaemon):
            call(pair, "status")
        assert time.monotonic() - t0 < 2.5


class TestThreading:
    def test_slow_handler_does_not_block_the_loop(self, admin: AdminService,
                                                  loop: asyncio.AbstractEventLoop,
                                                  pair: tuple[Any, Any]) -> None:
        """While an async handler waits, the loop keeps ticking and other requests answer."""
        ticks = [0]

        async def ticker() -> None:
            while True:
                ticks[0] += 1
                await asyncio.sleep(0.01)

        task = asyncio.run_coroutine_threadsafe(ticker(), loop)

        async def slow(_a: dict[str, str]) -> dict[str, Any]:
            await asyncio.sleep(0.6)
            return {"slow": True}

        admin.register("slow", slow)
        admin.register("fast", lambda a: {"fast": True})
        slow_result: list[Any] = []
        t = threading.Thread(target=lambda: slow_result.append(call(pair, "slow")))
        t.start()
        time.sleep(0.1)
        before = ticks[0]
        t0 = time.monotonic()
        assert {"fast": True} == call(pair, "fast")
        fast_s = time.monotonic() - t0
        t.join(3.0)
        task.cancel()
        assert [{"slow": True}] == slow_result
        assert fast_s < 0.5, "the fast request waited for the slow one"
        assert ticks[0] - before >= 10, "the loop stopped ticking during the slow handler"

    def test_reply_from_another_thread_after_callback_returned(
            self, server: zenoh.Session, pair: tuple[Any, Any]) -> None:
        """zenoh-python 1.10 fact the service relies on: a Query can be answered later, elsewhere."""
        held: list[zenoh.Query] = []
        q = server.declare_queryable(f"{PREFIX}/raw", held.append)
        try:
            def answer_later() -> None:
                while not held:
                    time.sleep(0.005)
                time.sleep(0.1)
                held[0].reply(f"{PREFIX}/raw", b"late")
                held[0].drop()

            t = threading.Thread(target=answer_later)
            t.start()
            c = open_session(pair[1])
            try:
                replies = list(c.get(f"{PREFIX}/raw", timeout=2.0))
            finally:
                close_session(c)
            t.join(2.0)
            assert [b"late"] == [r.ok.payload.to_bytes() for r in replies if r.ok is not None]
        finally:
            q.undeclare()


class TestStreamPublisher:
    def test_decimates_and_publishes_json(self, server: zenoh.Session,
                                          pair: tuple[Any, Any]) -> None:
        """offer() publishes at most max_rate_hz (fake clock) and counts what it skipped."""
        now = [0]
        pub = StreamPublisher(server, PREFIX, "status", max_rate_hz=10.0,
                              clock_ns=lambda: now[0])
        got: list[bytes] = []
        c = open_session(pair[1])
        sub = c.declare_subscriber(f"{PREFIX}/stream/status",
                                   lambda s: got.append(s.payload.to_bytes()))
        try:
            time.sleep(0.2)   # let the subscription propagate
            sent = 0
            for i in range(100):   # 100 offers over 1 s of fake time at 10 Hz -> 10 sent
                now[0] = i * 10_000_000
                sent += pub.offer({"i": i})
            deadline = time.monotonic() + 2.0
            while len(got) < sent and time.monotonic() < deadline:
                time.sleep(0.01)
            assert 10 == sent == pub.published
            assert 90 == pub.decimated
            assert [{"i": i} for i in range(0, 100, 10)] == [msgspec.json.decode(b) for b in got]
        finally:
            sub.undeclare()
            close_session(c)
            pub.close()

    def test_closed_publisher_never_raises(self, server: zenoh.Session) -> None:
        """After close() an offer is counted as decimated, not an exception in a task tick."""
        pub = StreamPublisher(server, PREFIX, "x")
        pub.close()
        assert not pub.offer({"a": 1})
        assert 1 == pub.decimated


class TestFeedbackProfile:
    """``teleopctl feedback [--profile NAME]``: the handler, without zenoh."""

    def test_lists_selects_and_refuses(self) -> None:
        from teleopd.pipeline.control.feedback import FeedbackConfig, SpringMapper
        from teleopd.services.admin.handlers import feedback_profile

        springs = SpringMapper(FeedbackConfig())
        listed = feedback_profile(springs, {})
        assert listed["ok"] and listed["profile"] == "average"
        assert "participant-7" in listed["profiles"] and listed["force_cap_n"] == 25.3
        chosen = feedback_profile(springs, {"profile": "participant-3"})
        assert chosen["ok"] and springs.profile == "participant-3"
        assert chosen["force_cap_n"] == 30.0          # participant 3: Sx max 3000 N/m x 10 mm
        bad = feedback_profile(springs, {"profile": "nobody"})
        assert not bad["ok"] and "unknown" in bad["error"] and springs.profile == "participant-3"
        typo = feedback_profile(springs, {"profil": "average"})
        assert not typo["ok"] and "profil" in typo["error"]
