"""`marse-study`: every controller tuned alike on one scenario, then compared on the same held-out draws.

    marse-study [--config configs/study.toml] [--out results/study] [--force] [--set KEY=VALUE ...] [--quiet]

For each controller of ``study.controllers`` (PID, computed-torque PD, classical SMC, FPID, NFSMC,
NCFPIDSMC):
1. **tune** with marse-tune's default tuner (Adam on the pathwise gradient, tanh boundary layer
   annealed, the best of the start and the validated iterates returned; tuning/tune.py) on the
   scenario and loss of ``study.tuning``, with its budget (train.steps x train.seeds rollouts of the
   whole motion), from the controller's initial gain file (``[init]``; a list: the one with the
   lowest cost on the validation draws), every gain the law reads (``Controller.uses``), once per
   ``study.tuning_seeds`` (other training draws; one compiled step per controller);
2. **select** the law's gains: of its tuned seeds and its initial gains, the lowest mean tuning cost
   (exact sign, float64) on ``study.validation_draws`` draws shared by every controller and
   disjoint from every training draw (the initial gains compete so that a law the tuner made worse
   is compared at its start);
3. **evaluate** every seed's gains (and the initial ones on the nominal set, and wherever selected)
   with marse-mc's rollouts on the same draws of each evaluation set: "nominal", ``test_draws``
   draws (``test_draws_gpu`` where a GPU is present) of the scenario's own ranges (``marse-mc
   --config OUT/scenario.toml --seed study.seed`` reproduces it), and each ``[stress.NAME]`` table
   (marse-mc settings over the scenario's, outside its ranges), ``stress_draws`` draws.

Outputs in OUT (built beside it and moved into place in one rename; checked before any work):
summary.json, gains/NAME.toml (the selected gains), scenario.toml (the evaluation scenario, for
``marse-mc --config``), tuning/NAME.toml (each controller's tuning config, for ``marse-tune
--config ... --seed S``), README.md (generated from summary.json: a table per evaluation set, the
paper's claims with verdicts; a difference smaller than the spread over tuning seeds is a tie), and
plots: rmse_per_joint.png, pareto.png, worst.png.

``--set`` overrides a key of the study config (``study.test_draws=100``, ``stress.rate_500hz.control_rate=250.0``)
or of its tuning config (``train.steps=10``), values in TOML syntax.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time

import jax

from marse_jax import streams
from marse_jax.config import ConfigError, gain_file_text
from marse_jax.outputs import OutputError, check_folder, staged_folder, write_file
from marse_jax.sharding import cpu_codegen_flags, use_all_cpu_cores
from tuning.study.stats import claims
from tuning.study.protocol import choose_start, eval_sets, evaluate, load_study, tune_controller
from tuning.study.report import build_summary, plots, readme, scenario_text, tuning_text


def _parse(argv):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--config", default="configs/study.toml", help="study config (TOML)")
    ap.add_argument("--out", default="results/study", help="output folder")
    ap.add_argument("--force", action="store_true", help="replace --out if it exists and is not empty")
    ap.add_argument("--set", nargs="+", action="extend", default=[], metavar="KEY=VALUE",
                    help="override a key of the study or its tuning config (repeat it, or give several)")
    ap.add_argument("--quiet", action="store_true")
    ap.add_argument("--report", metavar="DIR", help="only rewrite DIR/README.md and the claims of DIR/summary.json from its summary (no run)")
    return ap.parse_args(argv)


def rewrite_report(folder: str) -> None:
    """README.md and the claims of a study's summary.json made anew from that summary."""
    path = os.path.join(folder, "summary.json")
    try:
        summary = json.load(open(path))
        summary["claims"] = claims(summary)
        text = readme(summary)
    except (OSError, ValueError, KeyError) as exc:
        raise ConfigError(f"--report {folder!r}: not an output of marse-study ({type(exc).__name__}: {exc})") from None
    write_file(path, json.dumps(summary, indent=1))
    write_file(os.path.join(folder, "README.md"), text)


def main(argv=None):
    args = _parse(argv)
    use_all_cpu_cores()  # before anything starts JAX's backend: one host device per core
    cpu_codegen_flags()
    try:
        if args.report:
            rewrite_report(args.report)
            return
        study = load_study(args.config, args.set)
        check_folder(args.out, "--out", args.force)
        study["out"] = args.out
    except (ConfigError, OutputError) as exc:
        print(f"marse-study: {exc}", file=sys.stderr)
        raise SystemExit(2)
    say = (lambda *a: None) if args.quiet else (lambda m: print(m, flush=True))
    jax.config.update("jax_enable_x64", True)
    st = study["study"]
    gpu = jax.default_backend() == "gpu"
    sizes = {s: st["test_draws_gpu" if gpu else "test_draws"] if s == "nominal" else st["stress_draws_gpu" if gpu else "stress_draws"]
             for s in eval_sets(study)}
    t_start = time.perf_counter()
    say(f"marse-study: {len(st['controllers'])} controllers x {len(st['tuning_seeds'])} tuning seeds, then {sizes['nominal']} draws of "
        f"the scenario and {st['stress_draws_gpu' if gpu else 'stress_draws']} of each of {len(study['stress'])} stress sets "
        f"({jax.device_count()} x {jax.devices()[0].device_kind})")
    val_key = streams.key("study validation", st["seed"])
    tuned = {}
    for name in st["controllers"]:
        start_costs = choose_start(study, name, st["validation_draws"], val_key, say)
        tuned[name] = tune_controller(name, study["configs"][name], study["tables"][name], st["tuning_seeds"], st["validation_draws"], val_key, say)
        tuned[name]["start_validation"] = start_costs
    t_tuned = time.perf_counter()
    say("marse-study: evaluation")
    results = evaluate(study, tuned, sizes, say)
    t_eval = time.perf_counter()
    timing = {"tuning_s": t_tuned - t_start, "evaluation_s": t_eval - t_tuned}
    summary = build_summary(study, tuned, results, sizes, timing)
    with staged_folder(args.out) as tmp:
        os.makedirs(os.path.join(tmp, "gains"))
        os.makedirs(os.path.join(tmp, "tuning"))
        for name in st["controllers"]:
            best = tuned[name]["best_seed"]
            write_file(os.path.join(tmp, "gains", f"{name}.toml"), gain_file_text(
                name, tuned[name]["runs"][best]["gains"], meta={"tuning_seed": best, "study": args.config},
                comment=(f"{name}'s best tuned gains of marse-study (seed {best} of {st['tuning_seeds']})" if best != "initial" else
                         f"{name}'s initial gains ({study['init'][name]}): no tuning seed of marse-study beat them on the validation draws")
                + "; see README.md beside gains/"))
            write_file(os.path.join(tmp, "tuning", f"{name}.toml"), tuning_text(study["configs"][name], name))
        write_file(os.path.join(tmp, "scenario.toml"), scenario_text(study["configs"][st["controllers"][0]], study["tuning_path"]))
        plots(tmp, study, tuned, results, summary)
        summary["timing"]["total_s"] = time.perf_counter() - t_start
        write_file(os.path.join(tmp, "summary.json"), json.dumps(summary, indent=1))
        write_file(os.path.join(tmp, "README.md"), readme(summary))
    say(f"marse-study: wrote {args.out} ({summary['timing']['total_s'] / 60:.1f} min)")


if __name__ == "__main__":
    main()
