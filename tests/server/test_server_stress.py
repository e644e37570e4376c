"""palm-stress at CI size: load, killed clients, a SIGTERM restart, expiry, eviction and garbage,
with 0 lost, misrouted or wrong replies and 0 INTERNAL (README "Security" has a longer run)."""

import json
import subprocess
import sys


def test_palm_stress_small(tmp_path):
    out = tmp_path / "stress.json"
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "palm_server.stress",
            "--duration-s",
            "25",
            "--episodes",
            "4",
            "--restart-every-s",
            "10",
            "--kill-p",
            "0.05",
            "--garbage-every-s",
            "0.3",
            "--json",
            str(out),
            "--log-dir",
            str(tmp_path / "logs"),
        ],
        capture_output=True,
        text=True,
        timeout=240,
    )
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    res = json.loads(out.read_text())
    assert res["lost"] == res["misrouted"] == res["wrong"] == res["internal"] == res["garbage_unclean"] == 0
    assert res["server_restarts"] >= 1 and res["clients_killed"] >= 1 and sum(res["garbage"].values()) >= 20
    assert res["codes"]["OK"] >= 50 and res["codes"].get("INVALID_ARGUMENT", 0) >= 10
    assert len(res["memory"]) >= 2 and "lost 0  misrouted 0  wrong 0  INTERNAL 0" in r.stdout
