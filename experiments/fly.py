"""Closed-loop flights with and without introspection: distance per intervention (paper §V-C).

    python experiments/fly.py                                    # demo: under 20 CPU minutes
    python experiments/fly.py --config smoke --workdir /tmp/fly  # seconds (untrained network)
    python experiments/fly.py --config paper --introspection-run checkpoints/introspection/paper
    python experiments/fly.py --set seeds=5 --set loop.threshold=0.7
    python experiments/fly.py --config validation               # where the loop's choices are made
    python experiments/fly.py --config eval                     # the test protocol (12 x 60 s)
    python experiments/fly.py --merge dense/flights.json low/flights.json --workdir both
                                     # one table and Fig. 6 from runs flown a density at a time

Flies the simulated MAV at 1.5 m/s through low- and high-density forests, several seeds each,
under three perception conditions: the direct VO's map ("vo"), the same with the online
introspector's alerts triggering the 3 s emergency maneuvers ("vo+introspection"), and exact
depth ("exact", the upper bound). A safety pilot intervenes when a crash is 0.5 s away, resets
the vehicle and the flight goes on. The introspector comes from train_introspection.py's run
folder (--introspection-run, default checkpoints/introspection/demo). Writes flights.json (per
condition: distance, interventions, alerts, distance per intervention with a 95 % interval),
distance_per_intervention.png (Fig. 6), flight_map.png (Fig. 7a), alert_strips.png (Fig. 7c),
intervention_strips.png and one file per flight under flights/ into --workdir (default
checkpoints/fly/<config>); run it again to resume (finished flights are kept). Several
processes (the distributed flags) split the flights between them.
"""

from __future__ import annotations

import sys
import time

from introspect_jax.cli import main_guard, make_parser, setup
from introspect_jax.runs import fly


def main(argv: list[str] | None = None) -> dict:
    parser = make_parser(__doc__, extra_presets=fly.EXTRA_PRESETS)
    parser.add_argument(
        "--introspection-run",
        default=None,
        help="train_introspection.py run folder (overrides the config's introspection_run)",
    )
    parser.add_argument("--workers", type=int, default=None, help="processes flying flights")
    parser.add_argument(
        "--merge",
        nargs="+",
        default=None,
        metavar="FLIGHTS_JSON",
        help="fly nothing: merge these flights.json into --workdir (required, not a run folder) with the table and Fig. 6",
    )
    args, cfg, workdir = setup(parser, argv, fly.Config, fly.preset, "fly")
    if args.merge:
        if not args.workdir:
            parser.error("--merge needs --workdir (the folder for the merged table and figure)")
        return _merge(parser, args.merge, workdir)
    if args.introspection_run is not None:
        cfg = cfg.replace(introspection_run=args.introspection_run)
    if args.workers is not None:
        if args.workers < 1:
            parser.error("--workers must be >= 1")
        cfg = cfg.replace(workers=args.workers)
    t0 = time.perf_counter()
    try:
        summary = fly.run(cfg, workdir, progress=not args.no_progress)
    except FileNotFoundError as e:
        parser.error(str(e))
    print(fly.table(summary))
    print(
        f"wrote {workdir}/flights.json and the figures; {summary['flown_this_run']} flights "
        f"flown in {time.perf_counter() - t0:.0f} s",
        file=sys.stderr,
    )
    return summary


def _merge(parser, paths: list[str], workdir) -> dict:
    try:
        merged = fly.merge_run(paths, workdir)
    except (OSError, ValueError) as e:
        parser.error(f"--merge: {e}")
    print(fly.table(merged))
    print(f"wrote {workdir}/flights.json and distance_per_intervention.png", file=sys.stderr)
    return merged


if __name__ == "__main__":
    sys.exit(main_guard(main))
