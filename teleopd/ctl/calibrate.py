"""
``teleopctl calibrate``: start the F/T calibration arc and follow it with a progress bar.

Ctrl-C aborts the arc (the arm decelerates within its limits), so the command is safe to
interrupt.  ``--thermal`` records one arc for the thermal model (repeat during a warm-up),
``--thermal-fit`` fits it, ``--rebias`` re-biases in the calibration pose (``--rebias-here``:
where the arm stands, no motion), ``--abort`` / ``--status`` do what they say.
"""

from __future__ import annotations

import json
import sys
import time
from typing import Any, TextIO

from teleopd.ctl.client import AdminCallError, AdminClient, NoDaemon


def _bar(progress: float, phase: str, width: int = 30) -> str:
    n = int(round(progress * width))
    return f"[{'#' * n}{'.' * (width - n)}] {100 * progress:5.1f}% {phase:<10}"


def run(client: AdminClient, action: str, mode: str, where: str | None, wait: bool, out: TextIO,
        poll_s: float = 0.25, max_s: float = 300.0) -> int:
    """Exit codes as teleopctl: 0 done, 1 refused/failed/aborted, 2 no daemon."""
    try:
        params = {"action": action, "mode": mode}
        if where is not None:
            params["where"] = where
        reply = client.call("calibrate", params)
    except NoDaemon as exc:
        print(f"teleopctl: {exc}", file=sys.stderr)
        return 2
    except AdminCallError as exc:
        print(f"teleopctl: calibrate: {exc.body.get('error', exc.body)}", file=sys.stderr)
        return 1
    if not reply.get("ok", False):
        print(f"teleopctl: calibrate: {reply.get('error', reply)}", file=sys.stderr)
        return 1
    if action != "start" or not wait:
        print(json.dumps(reply, indent=2), file=out)
        return 0
    tty = out.isatty()
    t_end = time.monotonic() + max_s
    st: dict[str, Any] = {}
    misses = 0
    try:
        while time.monotonic() < t_end:
            time.sleep(poll_s)
            try:   # each poll gets the full per-call budget (the first call's is spent)
                st = client.call("calibrate", {"action": "status"}, timeout_s=client.timeout_s)
                misses = 0
            except (NoDaemon, AdminCallError) as exc:
                misses += 1
                if misses < 3:   # a busy daemon may miss one poll; the arc goes on regardless
                    continue
                print(f"\nteleopctl: lost the daemon during calibration: {exc} (the arc is "
                      "aborted by the daemon only on its own faults; check teleopctl status)",
                      file=sys.stderr)
                return 2
            phase = str(st.get("phase", "?"))
            line = _bar(float(st.get("progress", 0.0)), phase)
            print(("\r" + line) if tty else line, end="" if tty else "\n", file=out, flush=True)
            if phase in ("aborted", "none") or (phase == "done" and st.get("result")):
                break
    except KeyboardInterrupt:
        print("\nteleopctl: aborting the calibration arc", file=sys.stderr)
        try:
            client.call("calibrate", {"action": "abort"}, timeout_s=client.timeout_s)
        except (NoDaemon, AdminCallError):
            print("teleopctl: the abort did not get through: run `teleopctl calibrate --abort`",
                  file=sys.stderr)
        return 1
    print(file=out)
    res = st.get("result") or {}
    print(json.dumps(res, indent=2), file=out)
    return 0 if res.get("ok") else 1
