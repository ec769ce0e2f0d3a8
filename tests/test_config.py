"""Every config group composes and instantiates; typos and unknown choices are errors."""

from __future__ import annotations

from pathlib import Path

import pytest
from hydra import compose, initialize_config_module
from hydra.errors import ConfigCompositionException, MissingConfigException
from hydra.utils import get_method, instantiate

import tsopt
from tsopt.config import register_configs

CONF = Path(__file__).resolve().parents[1] / "conf"


def _choices(group: str) -> list[str]:
    return sorted(p.stem for p in (CONF / group).glob("*.yaml"))


@pytest.fixture(scope="module", autouse=True)
def hydra_ctx():
    register_configs()
    with initialize_config_module(config_module="tsopt.conf", version_base=None):
        yield


def test_groups_listed_in_design_exist():
    for group in ("system", "concept", "optimizer", "sensitivity", "solver", "experiment"):
        assert _choices(group), f"conf/{group}/ has no config"


@pytest.mark.parametrize("choice", _choices("system"))
def test_system_composes_and_instantiates(choice):
    cfg = compose("config", overrides=[f"system={choice}"])
    system = instantiate(cfg.system.model)
    criterion = instantiate(cfg.system.criterion)
    assert isinstance(system, tsopt.AbstractSystem)
    assert isinstance(criterion, tsopt.AbstractCriterion)


@pytest.mark.parametrize("choice", _choices("optimizer"))
def test_optimizer_composes_and_instantiates(choice):
    cfg = compose("config", overrides=[f"optimizer={choice}"])
    opt = instantiate(cfg.optimizer)
    assert opt.name == choice


@pytest.mark.parametrize("choice", _choices("solver"))
def test_solver_composes_and_instantiates(choice):
    cfg = compose("config", overrides=[f"solver={choice}"])
    assert isinstance(instantiate(cfg.solver), tsopt.Solver)


@pytest.mark.parametrize("choice", _choices("concept"))
def test_concept_composes_and_frees_its_groups(choice):
    cfg = compose("config", overrides=[f"concept={choice}"])
    system = instantiate(cfg.system.model)
    space = tsopt.DesignSpace(system, cfg.concept.groups)
    assert cfg.concept.name == choice
    assert space.names == tsopt.DesignSpace.for_concept(system, choice).names


@pytest.mark.parametrize("choice", _choices("sensitivity"))
def test_sensitivity_composes(choice):
    cfg = compose("config", overrides=[f"sensitivity={choice}"])
    assert cfg.sensitivity.method == choice


@pytest.mark.parametrize("choice", _choices("experiment"))
def test_experiment_composes(choice):
    cfg = compose("config", overrides=[f"experiment={choice}"])
    assert cfg.experiment_name == choice
    assert (cfg.benchmark is None) != (cfg.analysis is None), "an experiment is a benchmark or an analysis"
    if cfg.benchmark is not None:
        for name, node in cfg.benchmark.optimizer_configs.items():
            # a key is the optimizer's name, or the name and a variant (multistart_clustered, cmaes_bipop)
            opt = instantiate(node).name
            assert name == opt or name.startswith(opt + "_"), (name, opt)
    else:
        assert callable(get_method(cfg.analysis.fn))
    assert isinstance(instantiate(cfg.system.model), tsopt.AbstractSystem)


def test_benchmark_narrowing_overrides():
    cfg = compose("config", overrides=["experiment=pendulum_benchmark", "benchmark.concepts=[global]",
                                       "benchmark.optimizers=[lbfgsb]"])
    assert list(cfg.benchmark.concepts) == ["global"]
    assert list(cfg.benchmark.optimizers) == ["lbfgsb"]


def test_misspelled_key_is_an_error_naming_it():
    with pytest.raises(ConfigCompositionException) as err:
        compose("config", overrides=["system.model.cc=3"])
    assert "cc" in str(err.value.__cause__) or "cc" in str(err.value)


def test_misspelled_optimizer_option_is_an_error():
    with pytest.raises(ConfigCompositionException):
        compose("config", overrides=["optimizer=cmaes", "optimizer.sigma=0.3"])


def test_unknown_choice_is_an_error_naming_it():
    with pytest.raises(MissingConfigException) as err:
        compose("config", overrides=["optimizer=foo"])
    assert "foo" in str(err.value)


def test_wrong_type_is_an_error():
    with pytest.raises(ConfigCompositionException):
        compose("config", overrides=["solver.rtol=tight"])


def test_config_module_names_no_system():
    """tsopt/config.py imports the systems registry only; each system's schemas live in its package."""
    import ast

    tree = ast.parse((Path(tsopt.__file__).parent / "config.py").read_text())
    imported = {n.module for n in ast.walk(tree) if isinstance(n, ast.ImportFrom)}
    imported |= {a.name for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names}
    assert "tsopt.systems" in imported
    assert not [m for m in imported if m.startswith("tsopt.systems.")], imported


def test_system_schemas_come_from_the_registry():
    """Every ``system`` schema in the ConfigStore is one a system's ``schemas()`` lists, under
    the name the YAML files' defaults lists use; each system's schema module is its own package's."""
    import yaml
    from hydra.core.config_store import ConfigStore

    from tsopt.systems import SCHEMAS, SYSTEMS

    assert set(SCHEMAS) == set(SYSTEMS)
    listed = {}
    for system, path in SCHEMAS.items():
        assert path == f"tsopt.systems.{system}.config.schemas", path
        for (group, name), node in get_method(path)().items():
            assert name.endswith("_schema") and (group, name) not in listed, (system, group, name)
            listed[(group, name)] = node
    stored = {("system", name.removesuffix(".yaml")) for name in ConfigStore.instance().repo["system"]}
    assert stored == set(listed)
    used = set()
    for path in (CONF / "system").glob("*.yaml"):
        used |= {("system", e) for e in yaml.safe_load(path.read_text())["defaults"] if str(e).endswith("_schema")}
    assert used <= stored, used - stored


def test_a_registered_system_brings_its_schemas(monkeypatch):
    """``register_system(..., schemas=path)``: register_configs stores what that function returns."""
    from hydra.core.config_store import ConfigStore

    from tsopt import systems

    monkeypatch.setitem(systems.SYSTEMS, "extra", tsopt.TunedMassDamper)  # restored afterwards; SCHEMAS below
    systems.register_system("extra", tsopt.TunedMassDamper, schemas=f"{__name__}._extra_schemas")
    repo = ConfigStore.instance().repo["system"]
    try:
        register_configs()
        assert repo["extra_test_schema.yaml"].node.model._target_ == "tsopt.TunedMassDamper"
    finally:
        repo.pop("extra_test_schema.yaml", None)
        systems.SCHEMAS.pop("extra", None)


def _extra_schemas():
    from tsopt.config import SquaredStateConf, SystemConf
    from tsopt.systems.tmd.config import TMDConf

    return {("system", "extra_test_schema"): SystemConf(name="extra", model=TMDConf(), criterion=SquaredStateConf(state="x1"))}


def test_no_public_name_shadows_a_submodule():
    # `from tsopt.x import x` in tsopt/__init__.py once made `tsopt.simulate` and `tsopt.gather`
    # functions that hid their modules (Hydra _target_ paths and `import tsopt.x as m` broke)
    import importlib
    import inspect
    import pkgutil

    import tsopt

    for info in pkgutil.walk_packages(tsopt.__path__, prefix="tsopt."):
        module = importlib.import_module(info.name)
        parent, _, leaf = info.name.rpartition(".")
        attr = getattr(importlib.import_module(parent), leaf, None)
        assert attr is None or attr is module or inspect.ismodule(attr), f"{parent}.{leaf} is {attr!r}, not the module"
