"""On-policy introspection: fly, add the flown frames, retrain, for a few rounds (issue 18).

    python experiments/onpolicy.py                                   # demo: about an hour on a 2-core CPU
    python experiments/onpolicy.py --config smoke --workdir /tmp/op  # a test's seconds
    python experiments/onpolicy.py --set rounds=3 --set alert_rate=0.05

Round 0: the plain VO flies training forests through the closed loop (the safety pilot resetting
near-crashes, stereo depth recorded for the labels); the segments join the built-in forest's
training sequences and the VO's introspection model is trained. Round r >= 1: the vehicle flies
new training forests with round r - 1's model acting (maneuvers on alerts), the frames are added
and the model is retrained. Each round's flight threshold is the 1 - alert_rate quantile of its
score on the validation sequences, and the round is flown on the validation forests beside the
plain VO. Writes round_<r>/ (flights, introspection run, validation flights), validation_vo/ and
onpolicy.json into --workdir (default checkpoints/onpolicy/<config>), prints the per-round
table; run it again to resume. The last round's run folder and threshold go to fly.py:
--introspection-run <workdir>/round_<R>/introspection --set loop.threshold=<threshold>.
"""

from __future__ import annotations

import sys

from introspect_jax.cli import main_guard, make_parser, setup
from introspect_jax.runs import onpolicy


def main(argv: list[str] | None = None) -> dict:
    parser = make_parser(__doc__, extra_presets=onpolicy.EXTRA_PRESETS)
    args, cfg, workdir = setup(parser, argv, onpolicy.Config, onpolicy.preset, "onpolicy")
    summary = onpolicy.run(cfg, workdir, progress=not args.no_progress)
    print(onpolicy.table(summary))
    fin = summary["final"]
    print(
        f"wrote {workdir}/onpolicy.json in {summary['seconds']:.0f} s; the last model: "
        f"--introspection-run {fin['introspection_run']} --set loop.threshold={fin['threshold']:.4f}",
        file=sys.stderr,
    )
    return summary


if __name__ == "__main__":
    sys.exit(main_guard(main))
