"""``hmd course``: the course's shipped models.

    hmd course list                          # every shipped run: world, epochs, test metrics (and real_sample's)
    hmd course train [NAME ...] [--out DIR]  # the committed recipe: train (resumable) and export
    hmd course export [NAME ...]             # export finished training runs again (no training)
    hmd course check [NAME ...] [--full]     # reload each shipped model and recompute its metrics
    hmd course mcmc [INPUT ...] [--sampler emcee nuts hmc] [--out DIR]
                                             # notebook 05's converged MCMC chains on the shipped models

``train`` trains into ``<cache>/course-train/<name>`` (an interrupted run continues where it stopped) and
exports to ``hmdlib/course/weights`` (or ``--out``); the ``real_*`` runs (notebook 07), trained on the Bandai data
of ``../shared/data`` only when named, export to the repository's ``real_sample/models``. Runs that freeze model 0's decoder are ordered after
model 0; started separately, they need model 0's training checkpoint in the cache.
"""

from __future__ import annotations

from pathlib import Path

from hmdlib.cli.options import add_subcommand


def add_parser(subparsers) -> None:
    p = add_subcommand(subparsers, "course", "train, list or check the course's shipped models", __doc__)
    sub = p.add_subparsers(dest="course_command", required=True)
    t = sub.add_parser("train", help="train and export course models (the recipe)")
    t.add_argument("names", nargs="*", help="runs to train (default: all, in the recipe's order)")
    t.add_argument("--out", type=Path, default=None, help="export folder (default: the package's weights)")
    t.add_argument(
        "--cache-dir", type=Path, default=None, help="cache (default: $HMD_CACHE_DIR or ~/.cache/hmdlib)"
    )
    t.add_argument("--threads", type=int, default=1, help="torch threads per process (default 1)")
    t.add_argument("--progress", action="store_true", help="tqdm progress bars on stderr")
    t.set_defaults(func=run_train)
    e = sub.add_parser("export", help="export finished training runs again (no training)")
    e.add_argument("names", nargs="*", help="runs to export (default: every VAE run of the recipe)")
    e.add_argument("--out", type=Path, default=None, help="export folder (default: the package's weights)")
    e.add_argument("--cache-dir", type=Path, default=None)
    e.add_argument("--threads", type=int, default=1)
    e.set_defaults(func=run_export)
    c = sub.add_parser("check", help="reload shipped models and recompute their test metrics")
    c.add_argument("names", nargs="*", help="runs to check (default: all shipped)")
    c.add_argument("--cache-dir", type=Path, default=None)
    c.add_argument("--full", action="store_true", help="recompute the metrics on all test windows (slower)")
    c.set_defaults(func=run_check)
    m = sub.add_parser("mcmc", help="run notebook 05's MCMC chains on the shipped models and ship them")
    m.add_argument("names", nargs="*", help="inputs (default: ambiguous unambiguous)")
    m.add_argument("--out", type=Path, default=None, help="export folder (default: the package's weights)")
    m.add_argument("--cache-dir", type=Path, default=None)
    m.add_argument("--threads", type=int, default=1, help="torch threads (default 1: the decoder is small)")
    m.add_argument(
        "--sampler",
        nargs="+",
        default=["emcee"],
        choices=["emcee", "nuts", "hmc"],
        help="samplers to run, one after another (default: emcee)",
    )
    m.add_argument("--progress", action="store_true", help="the samplers' progress bars on stderr")
    m.set_defaults(func=run_mcmc)
    ls = sub.add_parser("list", help="list the shipped models")
    ls.set_defaults(func=run_list)


def run_train(args) -> int:
    import torch

    from hmdlib.course import train_course

    torch.set_num_threads(max(1, args.threads))

    def done(name: str, seconds: float) -> None:
        print(f"{name}: exported ({seconds:.0f} s)", flush=True)

    train_course(args.names or None, args.out, args.cache_dir, progress=args.progress, on_done=done)
    return 0


def run_export(args) -> int:
    import torch

    from hmdlib.course import export_course

    torch.set_num_threads(max(1, args.threads))
    export_course(
        args.names or None, args.out, args.cache_dir, on_done=lambda n, s: print(f"{n}: exported ({s:.0f} s)")
    )
    return 0


def run_mcmc(args) -> int:
    import torch

    from hmdlib.course.chains import train_chains

    torch.set_num_threads(max(1, args.threads))
    for sampler in args.sampler:
        train_chains(
            args.names or None,
            args.out,
            args.cache_dir,
            progress=args.progress,
            on_done=lambda n, s, sampler=sampler: print(
                f"{n}: {sampler} chains exported ({s:.0f} s)", flush=True
            ),
            sampler=sampler,
        )
    return 0


def run_check(args) -> int:
    from hmdlib.course import check_shipped, shipped_names

    names = args.names or shipped_names()
    for name in names:
        worst = check_shipped(name, cache_dir=args.cache_dir, full=args.full)
        print(f"{name}: metrics reproduced (largest relative difference {worst:.1e})", flush=True)
    return 0


def run_list(args) -> int:
    from hmdlib.course import course_runs, read_manifest, real_models_dir, shipped_names

    real = real_models_dir()
    present = [n for n, r in course_runs().items() if r.real and (real / f"{n}.json").is_file()]
    for name, folder in [(n, None) for n in shipped_names()] + [(n, real) for n in present]:
        m = read_manifest(name, folder)
        t = m["test_metrics"]
        print(
            f"{name:28s} {m['world']['name']:6s} {m['epochs']:3d} epochs  MPJPE {t['position_error_cm']:.2f} cm  "
            f"legs {t['legs_position_error_cm']:.2f} cm  head+hands {t['head_hands_position_error_cm']:.2f} cm"
            + ("  (real_sample/models, CC BY-NC 4.0)" if folder else "")
        )
    return 0
