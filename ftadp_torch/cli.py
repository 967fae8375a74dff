"""The command lines over :func:`~ftadp_torch.train.train`: ``ftadp-train``,
``ftadp-optimum`` and ``ftadp-class-optimum``, thin ``@hydra.main`` wrappers on the
configs shipped in the package (``pkg://ftadp_torch.conf``).

Exit codes: 2 a bad value (one line naming the key) or a missing optional package (one
line naming the extra), 3 a run whose every robot diverged (``ftadp-optimum``'s run up
to ``trainer.optimum.hold``: robot 0's), 4 ``ftadp-optimum`` with no start of the
optimal control problem converged.  In a multirun (``-m``) a
refused, failed or diverged job is recorded instead and the sweep goes on.
"""

from __future__ import annotations

import importlib.util
import json
import math
import os
import sys
import traceback

from omegaconf import DictConfig

from .config import ConfigError
from .io import save_json, save_npz

CONFIG_PATH = "pkg://ftadp_torch.conf"

# the Hydra plugins behind a config group choice, and the extra that installs each
_PLUGINS = {
    ("hydra/launcher", "joblib"): ("hydra_plugins.hydra_joblib_launcher", "sweeps"),
    ("hydra/launcher", "slurm"): ("hydra_plugins.hydra_submitit_launcher", "sweeps"),
    ("hydra/launcher", "submitit_slurm"): ("hydra_plugins.hydra_submitit_launcher", "sweeps"),
    ("hydra/launcher", "submitit_local"): ("hydra_plugins.hydra_submitit_launcher", "sweeps"),
    ("hydra/sweeper", "optuna"): ("hydra_plugins.hydra_optuna_sweeper", "sweeps"),
    ("hydra/sweeper", "tune"): ("hydra_plugins.hydra_optuna_sweeper", "sweeps"),
}


def missing_plugin(argv: list[str]) -> str | None:
    """The one-line message for a command line that names a launcher or sweeper whose
    plugin is not installed (``None`` when all are there)."""
    for arg in argv:
        group, _, choice = arg.lstrip("+~").partition("=")
        need = _PLUGINS.get((group, choice))
        if need is None:
            continue
        module, extra = need
        try:
            found = importlib.util.find_spec(module) is not None
        except ModuleNotFoundError:
            found = False
        if not found:
            return f"{group}={choice} needs a Hydra plugin: pip install 'ftadp_torch[{extra}]'"
    return None


def objective_value(metrics: dict, name: str) -> float:
    """The value a sweeper minimises: ``metrics[name]`` as a float, ``inf`` where it is
    missing, ``None`` or not finite (a diverged or refused job)."""
    value = metrics.get(name)
    if isinstance(value, bool) or not isinstance(value, int | float):
        return math.inf
    value = float(value)
    return value if math.isfinite(value) else math.inf


def _in_multirun() -> bool:
    try:
        from hydra.core.hydra_config import HydraConfig
        from hydra.types import RunMode

        return HydraConfig.get().mode == RunMode.MULTIRUN
    except Exception:
        return False


def _refuse_missing_plugin() -> None:
    msg = missing_plugin(sys.argv[1:])
    if msg is not None:
        print(msg, file=sys.stderr)
        raise SystemExit(2)


def main() -> None:
    """``ftadp-train``: Hydra's command line over :func:`~ftadp_torch.train.train`.

    In a multirun a refused (bad value), failed (an exception) or diverged job writes its
    ``metrics.json`` with ``status`` and ``reason`` and the sweep goes on; the task
    returns a float always: the metric named by ``trainer.objective`` (``inf`` where it
    is undefined), for a tuning sweeper."""
    _refuse_missing_plugin()
    import hydra

    from .train import run_dir_of, train

    @hydra.main(config_path=CONFIG_PATH, config_name="config", version_base="1.3")
    def _main(cfg: DictConfig) -> float:
        multirun = _in_multirun()
        objective = str(cfg.trainer.get("objective", "cost"))
        try:
            metrics = train(cfg)
        except ConfigError as e:
            print(str(e), file=sys.stderr)
            if not multirun:
                raise SystemExit(2) from None
            save_json(run_dir_of(cfg) / "metrics.json", {"status": "refused", "reason": str(e)})
            return math.inf
        except SystemExit as e:
            if not multirun or e.code != 3:  # an interrupt stops the sweep
                raise
            return math.inf  # diverged: its metrics.json says so
        except Exception as e:
            if not multirun:
                raise
            traceback.print_exc()
            reason = f"{type(e).__name__}: {e}".splitlines()[0]
            save_json(run_dir_of(cfg) / "metrics.json", {"status": "failed", "reason": reason})
            return math.inf
        return objective_value(metrics, objective)

    _main()
    if not any(a in ("-m", "--multirun") for a in sys.argv[1:]):
        _exit_now()


def _exit_now() -> None:
    """End a finished single run's process at once: its files are closed (every output
    is written, fsynced and closed by the run itself), the logs flushed here; the
    interpreter's teardown of torch's compiler state after a compiled run costs about
    1.3 s on a 2-core CPU and saves nothing.  Not in a multirun, whose launcher may
    still have workers to stop."""
    import logging

    logging.shutdown()
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(0)


def optimum_main() -> None:
    """``ftadp-optimum [overrides]``: ``J*`` of the run that ``ftadp-train`` with the same
    overrides would make (robot 0's initial state), printed and written to
    ``optimum.json`` in the run directory; needs the extra ``[opt]`` (CasADi).  With
    ``trainer.optimum.hold=t_h`` (s) it runs that run up to ``t_h`` first (its outputs
    in the same directory) and solves from where it is then
    (:func:`~ftadp_torch.run_metrics.held_optimum`): ``held_optimal_cost``, the least
    cost of any input that agrees with the run's until ``t_h``."""
    import hydra

    from .build import build
    from .config import validate
    from .optimum import MissingExtra
    from .run_metrics import RunDiverged, held_optimum, optimum_of
    from .train import run_dir_of

    @hydra.main(config_path=CONFIG_PATH, config_name="config", version_base="1.3")
    def _main(cfg: DictConfig) -> float | None:
        run_dir = run_dir_of(cfg)
        try:
            cfg = validate(cfg)
            if float(cfg.trainer.optimum.hold) > 0:
                held = held_optimum(cfg, run_dir)
                out, sol = (None, None) if held is None else held
            else:
                sol = optimum_of(cfg, build(cfg).x0[0])
                out = None if sol is None else sol.summary()
        except (ConfigError, MissingExtra) as e:
            print(str(e), file=sys.stderr)
            raise SystemExit(2) from None
        except RunDiverged as e:
            print(str(e), file=sys.stderr)
            raise SystemExit(3) from None
        if sol is None:
            print("no start of the optimum converged", file=sys.stderr)
            raise SystemExit(4)
        run_dir.mkdir(parents=True, exist_ok=True)
        save_json(run_dir / "optimum.json", out)
        save_npz(run_dir / "optimum.npz", t=sol.t, x=sol.x, u=sol.u)
        print(json.dumps(out, indent=1))
        return out.get("held_optimal_cost", sol.cost)

    _main()


def class_optimum_main() -> None:
    """``ftadp-class-optimum [overrides]``: the lowest cost of the actor's policy class on
    the run that ``ftadp-train`` with the same overrides would make
    (:mod:`ftadp_torch.class_optimum`, settings ``trainer.class_optimum``), printed and
    written to ``class_optimum.json`` in the run directory."""
    import hydra

    from .class_optimum import search_run
    from .config import validate
    from .train import run_dir_of

    @hydra.main(config_path=CONFIG_PATH, config_name="config", version_base="1.3")
    def _main(cfg: DictConfig) -> float:
        try:
            cfg = validate(cfg)
            res = search_run(cfg, progress=bool(cfg.trainer.progress))
        except ConfigError as e:
            print(str(e), file=sys.stderr)
            raise SystemExit(2) from None
        out = res.summary()
        run_dir = run_dir_of(cfg)
        run_dir.mkdir(parents=True, exist_ok=True)
        save_json(run_dir / "class_optimum.json", out)
        print(json.dumps({k: v for k, v in out.items() if k != "weights"}, indent=1))
        return res.cost

    _main()


if __name__ == "__main__":
    main()
