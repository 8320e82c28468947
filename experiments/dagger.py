"""DAgger for the reactive arm (Ross et al. 2013): an image-only policy learned from the planner
on exact depth, round by round (issue 21).

    python experiments/dagger.py                                   # demo: CPU minutes
    python experiments/dagger.py --config smoke --workdir /tmp/dg  # a test's seconds
    python experiments/dagger.py --set 'betas=[1.0, 0.5, 0.25, 0.0]'

Round 0 flies the expert (the receding-horizon planner on exact depth, its command the lateral
component of its pursuit velocity) on training forests and records every frame's features and
the expert's command; each later round flies the previous round's policy (the expert flying a
frame with probability beta), labels every visited frame with the expert's command, aggregates
and refits the ridge regressor (its penalty chosen on the validation flights' labels); each
round's policy flies the validation forests alone. Writes round_<r>/ (training data, policy,
validation flights), validation_expert/ and dagger.json into --workdir (default
checkpoints/dagger/<config>) and prints the per-round table; run it again to resume. The chosen
policy goes to fly.py: --set reactive_run=<workdir>/round_<R>/policy.
"""

from __future__ import annotations

import sys

from introspect_jax.cli import main_guard, make_parser, setup
from introspect_jax.runs import dagger


def main(argv: list[str] | None = None) -> dict:
    parser = make_parser(__doc__, extra_presets=dagger.EXTRA_PRESETS)
    args, cfg, workdir = setup(parser, argv, dagger.Config, dagger.preset, "dagger")
    summary = dagger.run(cfg, workdir, progress=not args.no_progress)
    print(dagger.table(summary))
    print(
        f"wrote {workdir}/dagger.json in {summary['seconds']:.0f} s; the chosen policy: "
        f"--set reactive_run={summary['final']['policy']}",
        file=sys.stderr,
    )
    return summary


if __name__ == "__main__":
    sys.exit(main_guard(main))
