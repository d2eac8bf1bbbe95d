"""Several ``gear`` processes starting at once on one fresh Prefect home.

Each spawns Prefect's temporary server, and each server creates and migrates the same
SQLite database on its way up; without the start lock in ``flows/run_progress.py`` all but
one died on "table ... already exists" (measured: 9 of 15 starts failed over five rounds of
three on a loaded 2-core machine, and a bench's second run failed on its first start)."""
from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
STARTER = ("from flows.run_progress import EarlyServer\n"
           "server = EarlyServer()\n"
           "server.wait()\n"
           "import urllib.request, json\n"
           "with urllib.request.urlopen(server.url + '/health', timeout=5) as r:\n"
           "    print('answered', json.load(r))\n"
           "server.stop()\n")


def test_three_servers_started_at_once_on_a_fresh_home_all_answer(tmp_path):
    home = tmp_path / "prefect-home"
    env = {k: v for k, v in os.environ.items() if not k.startswith("PREFECT_")}
    env.update(PREFECT_HOME=str(home), PYTHONPATH=str(ROOT), PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS="180")
    starters = [subprocess.Popen([sys.executable, "-c", STARTER], cwd=ROOT, env=env, stdout=subprocess.PIPE,
                                 stderr=subprocess.PIPE, text=True) for _ in range(3)]
    results = [p.communicate(timeout=240) + (p.returncode,) for p in starters]
    for out, err, rc in results:
        assert rc == 0, err[-2000:]
        assert out.strip() == "answered True"
    assert (home / "prefect.db").exists()
    assert (home / "gear-server-start.lock").exists()
