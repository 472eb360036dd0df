"""The layer boundaries of ../shared/design/architecture.md, as checked contracts, and the one import package.

The import package ``lowfc`` is the service's folder with the clients' folder as ``lowfc.clients``
(pyproject's ``package-dir``). import-linter reads a package from one directory tree, so the
contracts run on the tree assembled as it is installed: the Python files of service/ as lowfc/,
those of clients/ as lowfc/clients/.
"""

import os
import shutil
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
EXE = shutil.which("lint-imports") or str(Path(sys.executable).with_name("lint-imports"))


@pytest.fixture(scope="module")
def installed_tree(tmp_path_factory) -> Path:
    """service/ as lowfc/ and clients/ as lowfc/clients/ (the Python files), as pip installs them."""
    root = tmp_path_factory.mktemp("tree")
    for src, dst in ((ROOT / "service", root / "lowfc"), (ROOT / "clients", root / "lowfc" / "clients")):
        for f in src.rglob("*.py"):
            target = dst / f.relative_to(src)
            target.parent.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(f, target)
    return root


def _lint(config: Path, tree: Path) -> subprocess.CompletedProcess:
    return subprocess.run([EXE, "--no-cache", str(config)], cwd=ROOT, capture_output=True, text=True,
                          env={**os.environ, "PYTHONPATH": str(tree)})


def test_import_contracts_hold(installed_tree):
    res = _lint(ROOT / "pyproject.toml", installed_tree)
    assert res.returncode == 0, res.stdout + res.stderr
    assert "Contracts: 5 kept, 0 broken" in res.stdout


@pytest.mark.parametrize("source,forbidden", [
    ("lowfc.optics", "hcipy"),  # the contracts see external imports
    ("lowfc.clients", "lowfc.daemon.codec"),  # ... and the client library's imports of the service's modules
    ("lowfc.learning", "lowfc.estimators"),  # ... and which way an import goes (training imports the estimators)
    ("lowfc.schemas", "pydantic"),  # ... and what the shared documents import
])
def test_a_contract_can_fail(installed_tree, tmp_path, source, forbidden):
    cfg = tmp_path / "contracts.toml"
    cfg.write_text(
        '[tool.importlinter]\nroot_packages = ["lowfc"]\ninclude_external_packages = true\n\n'
        '[[tool.importlinter.contracts]]\nname = "probe"\ntype = "forbidden"\n'
        f'source_modules = ["{source}"]\nforbidden_modules = ["{forbidden}"]\n')
    res = _lint(cfg, installed_tree)
    assert res.returncode != 0 and "BROKEN" in res.stdout, res.stdout + res.stderr


def test_the_package_list_names_every_package_of_both_folders():
    """pyproject's explicit package list (package-dir maps lowfc to service/, lowfc.clients to clients/)."""
    listed = set(tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]["packages"])
    found = {"lowfc." + ".".join(p.parent.relative_to(ROOT / "service").parts) if p.parent != ROOT / "service"
             else "lowfc" for p in (ROOT / "service").rglob("__init__.py")}
    found |= {".".join(("lowfc", "clients") + p.parent.relative_to(ROOT / "clients").parts)
              for p in (ROOT / "clients").rglob("__init__.py")}
    assert listed == found


def test_lowfc_is_the_only_import_package(tmp_path):
    """From anywhere but the repository: lowfc imports, service and clients do not exist."""
    code = ("import importlib.util as u, lowfc, lowfc.clients.rtc, lowfc.optics; "
            "print(u.find_spec('service') is None and u.find_spec('clients') is None)")
    res = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True, text=True,
                         env={k: v for k, v in os.environ.items() if k != "PYTHONPATH"})
    assert res.returncode == 0 and res.stdout.strip() == "True", res.stdout + res.stderr
