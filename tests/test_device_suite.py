"""The GPU benchmark suite's driver (benchmarks/device.py): its command list and its time shares.

The benchmarks themselves are not run here (they are the suite's job); what is tested is that
every command names a script that exists and declares the flags it is given, that a bad ``--only``
is refused by name, and that a benchmark past its share of the budget is stopped with its log.
"""

from __future__ import annotations

import importlib.util
import shlex
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _suite():
    spec = importlib.util.spec_from_file_location("device_suite", ROOT / "benchmarks" / "device.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_every_command_is_a_script_with_those_flags():
    mod = _suite()
    helps: dict[str, str] = {}
    for _name, full, quick, share in mod.SUITE:
        assert share > 0
        for args in (full, quick):
            script, *flags = shlex.split(args)
            assert (ROOT / "benchmarks" / script).is_file(), script
            if script not in helps:
                # The flags the script declares (reading its source: starting each script's
                # JAX for --help would cost the suite a minute).
                helps[script] = (ROOT / "benchmarks" / script).read_text()
            for flag in (f for f in flags if f.startswith("--")):
                assert f'"{flag}"' in helps[script], f"{script} has no {flag}"


def test_unknown_name_is_refused(capsys):
    with pytest.raises(SystemExit):
        _suite().main(["--only", "nets,warp-drive", "--dry-run"])
    assert "warp-drive" in capsys.readouterr().err


def test_dry_run_shares_the_budget(capsys):
    assert _suite().main(["--only", "nets,render", "--budget", "100", "--dry-run"]) == 0
    out = capsys.readouterr().out.splitlines()
    limits = [float(line.split()[1]) for line in out]
    assert sum(limits) == pytest.approx(100, abs=1)  # shares 0.15 : 0.10 of 100 s
    assert limits[0] == pytest.approx(60, abs=1)


def test_a_benchmark_past_its_share_is_stopped(tmp_path, monkeypatch):
    mod = _suite()
    slow = tmp_path / "slow.py"
    slow.write_text("import time\nprint('started', flush=True)\ntime.sleep(60)\n")
    monkeypatch.setattr(mod, "HERE", tmp_path)
    rc, seconds, log = mod._run("slow one", "slow.py", 3.0, tmp_path)
    assert rc is None and seconds < 30
    text = log.read_text()
    assert "started" in text and "stopped after 3 s" in text
