"""The dependency rules of DESIGN section 2, checked on the installed package.

import-linter (grimp) finds sub-packages by walking the package folder, and ``vp3d.sim`` etc.
live in top-level folders mapped in by ``package-dir``. So the check runs on a plain
(non-editable) install of the project into a temporary folder, where the layout is real.
"""

import ast
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _py_files(*folders):
    for folder in folders:
        yield from (ROOT / folder).rglob("*.py")


def _imports(path):
    tree = ast.parse(path.read_text(), filename=str(path))
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            yield from (a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            yield node.module


def test_contract_lists_every_core_module():
    """A new core module must join the 'pipeline never imports the simulator' contract."""
    import tomllib

    config = tomllib.loads((ROOT / "pyproject.toml").read_text())
    contract = config["tool"]["importlinter"]["contracts"][0]
    listed = set(contract["source_modules"])
    core = {f"vp3d.{p.stem if p.is_file() else p.name}" for p in (ROOT / "vp3d").iterdir()
            if (p.suffix == ".py" and p.stem != "__init__") or (p / "__init__.py").exists()}
    assert core - {"vp3d.cli"} == listed


def test_at_most_one_module_imports_pybullet():
    users = [p for p in _py_files("vp3d", "sim", "envs", "baselines", "experiments")
             if any(m.split(".")[0] == "pybullet" for m in _imports(p))]
    assert len(users) <= 1, users


@pytest.mark.parametrize("folder", ["vp3d", "sim", "envs", "baselines"])
def test_no_global_random_state(folder):
    banned = ("np.random.seed(", "np.random.rand(", "np.random.randn(", "np.random.randint(",
              "np.random.choice(", "np.random.uniform(", "np.random.normal(")
    for path in _py_files(folder):
        text = path.read_text()
        assert not any(b in text for b in banned), path
        assert "import random\n" not in text, path


def test_import_linter_contracts_hold(tmp_path):
    site = tmp_path / "site"
    subprocess.run([sys.executable, "-m", "pip", "install", "--quiet", "--no-deps",
                    "--no-build-isolation", "--no-compile", "--target", str(site), str(ROOT)],
                   check=True, capture_output=True, timeout=300)
    lint = Path(sys.executable).with_name("lint-imports")
    proc = subprocess.run([str(lint), "--config", str(ROOT / "pyproject.toml"), "--no-cache"],
                          cwd=tmp_path, env={"PYTHONPATH": str(site), "PATH": "/usr/bin:/bin"},
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "4 kept, 0 broken" in proc.stdout
