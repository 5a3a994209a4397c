"""Config to modules: weights files, plant factories under the trust rules (``runner/imports.py``)."""

import numpy as np
import pytest
from runner_helpers import SCEN1, write

import mann_torch as mt
from mann_torch.errors import ConfigError
from mann_torch.runner.builders import build_loop, build_plant, load_weights_file
from mann_torch.runner.config import load_config, parse_config
from mann_torch.runner.imports import import_factory

GOOD = {
    "W_hat_1": np.zeros(7),
    "V_hat_1": np.zeros((4, 6)),
    "W_hat_2": np.zeros(7),
    "V_hat_2": np.zeros((37, 6)),
}


def test_weights_npz_round_trip(tmp_path):
    """Weights written by one run load back through initial_weights.file and give the same trajectory."""
    cfg = load_config(SCEN1, ["horizon=0.2", "changes=[]"])
    loop, x0 = build_loop(cfg, "mann")
    w = {k: v.numpy() for k, v in loop.controller.weights_dict().items()}
    np.savez(tmp_path / "w.npz", **w)
    cfg2 = load_config(
        SCEN1,
        [
            "horizon=0.2",
            "changes=[]",
            f"initial_weights.file={tmp_path / 'w.npz'}",
            "initial_weights.seed=99",
        ],
    )
    loop2, _ = build_loop(cfg2, "mann")
    a = mt.simulate(loop, x0, (0, 0.2), rtol=1e-6, atol=1e-8)
    b = mt.simulate(loop2, x0, (0, 0.2), rtol=1e-6, atol=1e-8)
    assert (a.x - b.x).abs().max() == 0


def _npz(tmp_path, name, **arrays):
    p = tmp_path / name
    np.savez(p, **arrays)
    return p


@pytest.mark.parametrize(
    "arrays, match",
    [
        ({**GOOD, "W_hat_1": np.full(7, np.nan)}, r"non-finite values \(nan at index \[0\]\)"),
        ({**GOOD, "V_hat_2": np.full((37, 6), np.inf)}, "non-finite values"),
        ({**GOOD, "W_hat_1": np.array(["a"] * 7)}, "has dtype <U1; expected real numbers"),
        ({**GOOD, "W_hat_1": np.zeros(7, complex)}, "dtype complex128"),
        ({**GOOD, "W_hat_1": np.zeros(7, bool)}, "dtype bool"),
        ({**GOOD, "W_hat_1": np.array([None] * 7, dtype=object)}, "allow_pickle=False"),
    ],
    ids=["nan", "inf", "strings", "complex", "bool", "pickled-objects"],
)
def test_weights_files_with_bad_arrays(arrays, match, tmp_path):
    p = _npz(tmp_path, "w.npz", **arrays)
    with pytest.raises(ConfigError, match=match) as info:
        load_weights_file(p, "initial_weights.file")
    assert info.value.key == "initial_weights.file"


def test_weights_files_that_are_no_npz(tmp_path):
    good = _npz(tmp_path, "good.npz", **GOOD)
    (tmp_path / "trunc.npz").write_bytes(good.read_bytes()[:300])
    np.save(tmp_path / "one.npy", np.zeros(3))
    (tmp_path / "text.npz").write_text("W_hat_1: [0, 0]\n")
    for name in ("trunc.npz", "one.npy", "text.npz"):
        with pytest.raises(ConfigError, match=r"is not an \.npz archive"):
            load_weights_file(tmp_path / name, "initial_weights.file")


def test_weights_file_missing_arrays_is_refused_not_filled_at_random(tmp_path):
    p = _npz(tmp_path, "w.npz", W_hat_1=np.zeros(7), V_hat_1=np.zeros((4, 6)))
    cfg = load_config(SCEN1, ["horizon=0.2", f"initial_weights.file={p}"])
    with pytest.raises(ConfigError, match=r"lacks \['W_hat_2', 'V_hat_2'\]") as info:
        build_loop(cfg, "mann")
    assert info.value.key == "initial_weights.file"


def test_weights_file_without_memories_is_noted(tmp_path):
    p = _npz(tmp_path, "w.npz", **GOOD)
    cfg = load_config(SCEN1, ["horizon=0.2", f"initial_weights.file={p}"])
    notes = []
    build_loop(cfg, "mann", notes=notes)
    assert notes == ["initial_weights.file: no mu_1, mu_2 in the file: those memories start from mu_scheme"]
    notes = []
    build_loop(cfg, "nn", notes=notes)  # no memory: nothing assumed
    assert notes == []


# -- the trust model ---------------------------------------------------------------------------
def _cfg(factory, **params):
    return parse_config({"plant": {"factory": factory, "params": params}})


def test_stdlib_factory_is_refused_before_it_is_imported(tmp_path):
    mark = tmp_path / "PWNED"
    cfg = _cfg("os:system", command=f"touch {mark}")
    with pytest.raises(ConfigError, match=r"module 'os' is not in the config's folder.*--allow-import os"):
        build_plant(cfg, tmp_path)
    with pytest.raises(ConfigError, match="a Python function or a StrictFeedbackPlant subclass"):
        build_plant(cfg, tmp_path, allow_import=("os",))  # trusted, but a builtin: still not called
    with pytest.raises(ConfigError, match="not in the config's folder"):
        import_factory("antigravity:geohash", [tmp_path])  # importing it would open a browser
    assert not mark.exists()


def test_functions_of_packages_trusted_by_name_must_declare_a_plant(tmp_path):
    mark = tmp_path / "PWNED"
    cfg = _cfg("subprocess:call", args=["touch", str(mark)])
    with pytest.raises(ConfigError, match="does not declare that it returns a plant"):
        build_plant(cfg, tmp_path, allow_import=("subprocess",))
    assert not mark.exists()
    with pytest.raises(ConfigError, match="does not declare"):
        import_factory("mann_torch.runner.cli:main", [tmp_path])  # mann_torch is trusted, main is no factory
    assert isinstance(build_plant(_cfg("mann_torch.plants:paper_plant", n=2), tmp_path), mt.PaperPlant)
    assert isinstance(build_plant(_cfg("mann_torch.plants:PaperPlant", n=3), tmp_path), mt.PaperPlant)


def test_local_modules_are_trusted_but_only_their_own_public_functions_are_called(tmp_path):
    mark = tmp_path / "PWNED"
    write(tmp_path, "reexport.py", "from subprocess import call\n")
    write(tmp_path, "private.py", f"def _make():\n    open({str(mark)!r}, 'w')\n")
    write(tmp_path, "local.py", "import mann_torch as mt\n\ndef make(n=2):\n    return mt.paper_plant(n)\n")
    with pytest.raises(ConfigError, match=r"is subprocess\.call, defined in another module"):
        build_plant(_cfg("reexport:call", args=["touch", str(mark)]), tmp_path)
    with pytest.raises(ConfigError, match="private name"):
        build_plant(_cfg("private:_make"), tmp_path)
    assert not mark.exists()
    assert build_plant(_cfg("local:make", n=3), tmp_path).n == 3  # unannotated: fine from the config's folder
    with pytest.raises(ConfigError, match="not in the config's folder"):
        build_plant(_cfg("local:make"), tmp_path / "elsewhere")  # the same module, from another folder


def test_params_are_bound_before_the_factory_is_called(tmp_path):
    mark = tmp_path / "CALLED"
    write(tmp_path, "fac.py", f"def make(a):\n    open({str(mark)!r}, 'w')\n")
    with pytest.raises(
        ConfigError, match=r"plant.params: fac:make does not take the parameters \['b'\]"
    ) as info:
        build_plant(_cfg("fac:make", b=1), tmp_path)
    assert info.value.key == "plant.params" and not mark.exists()


@pytest.mark.parametrize(
    "source, match",
    [
        ("def make(:\n    pass\n", r"syntax error in bad\.py, line 1"),
        ("raise RuntimeError('boom at import')\n", "importing 'bad' raised RuntimeError: boom at import"),
        ("import nonexistent_dep_xyz\n", "No module named 'nonexistent_dep_xyz'"),
        (
            "def make():\n    raise ValueError('bad parameter')\n",
            r"bad:make\(\*\*plant.params\) raised ValueError",
        ),
        ("import sys\ndef make():\n    sys.exit(0)\n", "raised SystemExit"),
        ("def make():\n    return 42\n", "to return a StrictFeedbackPlant, got int"),
        ("x = 1\n", "has no attribute 'make'"),
        ("make = print\n", "a Python function or a StrictFeedbackPlant subclass"),
    ],
    ids=["syntax", "import-raises", "missing-dep", "raises", "sys-exit", "not-a-plant", "no-name", "builtin"],
)
def test_factories_that_fail(source, match, tmp_path, request):
    # a module name per case: an imported module stays in sys.modules, and one of the same name from
    # another folder is refused (it is not the config's)
    name = "bad_" + request.node.callspec.id.replace("-", "_")
    write(tmp_path, f"{name}.py", source)
    with pytest.raises(ConfigError, match=match.replace("bad", name)) as info:
        build_plant(_cfg(f"{name}:make"), tmp_path)
    assert info.value.key == "plant.factory"


def test_a_module_of_the_same_name_from_another_folder_is_refused(tmp_path):
    """A module imported from one config's folder is cached; another folder's config naming a module
    of the same name would silently get the first one, so it is refused."""
    for folder in ("a", "b"):
        write(
            tmp_path / folder,
            "same_name_plants.py",
            "import mann_torch as mt\n\ndef make():\n    return mt.paper_plant()\n",
        )
    assert build_plant(_cfg("same_name_plants:make"), tmp_path / "a").n == 2
    with pytest.raises(ConfigError, match=r"but in .*/a/same_name_plants\.py"):
        build_plant(_cfg("same_name_plants:make"), tmp_path / "b")


def test_a_plant_failing_its_probe_at_the_initial_state(tmp_path):
    """g = 1 - 0.01 x^2 is positive on the random probes but not at x(0) = 20."""
    write(
        tmp_path,
        "gx.py",
        "import mann_torch as mt\n\ndef make():\n"
        "    one = lambda x: 1.0 + 0 * x[..., 0]\n"
        "    g = lambda x: 1 - 0.01 * x[..., 0] ** 2\n"
        "    return mt.StrictFeedbackPlant([lambda x: -x[..., 0]], [g], [one])\n",
    )
    cfg = parse_config({"plant": {"factory": "gx:make"}, "initial_state": [20.0]})
    with pytest.raises(
        ConfigError, match=r"g\[0\]: expected g_1 > 0.*got -3 at the probe state x = \[20.0\]"
    ):
        build_loop(cfg, "mann", base_dir=tmp_path)


@pytest.mark.parametrize("device", ["mps", "xpu"])
def test_a_device_torch_names_but_this_build_lacks_is_a_config_error(device, monkeypatch):
    """'mps' on a Linux build passed the check, then failed at the first tensor (exit 1, 'unexpected')."""
    import torch

    from mann_torch.runner.builders import build_device

    if getattr(torch, device, None) is None:
        pytest.skip(f"torch has no torch.{device}")
    try:
        torch.empty(1, device=device)
        pytest.skip(f"this machine has {device}")
    except Exception:
        pass
    cfg = parse_config({"device": device})
    with pytest.raises(ConfigError, match="device: expected a device this machine's torch supports") as info:
        build_device(cfg)
    assert info.value.key == "device"
