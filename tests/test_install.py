"""What a plain (non-editable) install holds: a wheel with every module and the tabular
scripts, run from outside the checkout; and the ``man-rl`` console script."""

import shutil
import subprocess
import sys
import textwrap
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def test_a_wheel_install_runs_man_tabular_from_outside_the_checkout(tmp_path):
    source = tmp_path / "source"  # a copy: building in the checkout would leave build/ behind
    source.mkdir()
    for path in [ROOT / "pyproject.toml", ROOT / "README.md", *ROOT.glob("*.py")]:
        shutil.copy2(path, source / path.name)
    for package in ("tabular", "harness"):
        shutil.copytree(ROOT / package, source / package, ignore=shutil.ignore_patterns("__pycache__"))
    subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q", "-w",
                    str(tmp_path / "wheel"), str(source)], check=True, capture_output=True)
    (wheel,) = (tmp_path / "wheel").glob("man_rl-*.whl")
    site = tmp_path / "site"
    subprocess.run([sys.executable, "-m", "pip", "install", "--no-deps", "-q", "--target", str(site), str(wheel)],
                   check=True, capture_output=True)
    assert {"man.py", "envs.py", "cli.py", "tabular", "harness"} <= {p.name for p in site.iterdir()}
    work = tmp_path / "elsewhere"
    work.mkdir()
    run = textwrap.dedent(f"""
        import sys
        sys.path.insert(0, {str(site)!r})
        import cli
        assert cli.__file__.startswith({str(site)!r}), cli.__file__
        sys.argv = ["man", "tabular", "coupled", "--quick", "--out", "out"]
        cli.main()
    """)
    listing = subprocess.run([sys.executable, "-c", run.replace('"coupled", "--quick", "--out", "out"', "")],
                             cwd=work, capture_output=True, text=True)
    assert listing.returncode == 0, listing.stderr
    for name in ("chain_rule", "convergence", "coupled", "speed_vs_dims"):
        assert name in listing.stdout
    ran = subprocess.run([sys.executable, "-c", run], cwd=work, capture_output=True, text=True)
    assert ran.returncode == 0, ran.stderr
    assert (work / "out" / "coupled.csv").is_file()


def test_man_rl_is_the_same_command_as_man():
    scripts = Path(sys.executable).parent
    man, man_rl = (shutil.which(name, path=str(scripts)) for name in ("man", "man-rl"))
    assert man and man_rl, "install the project as README.md says"
    outputs = [subprocess.run([path, "--version"], capture_output=True, text=True).stdout for path in (man, man_rl)]
    assert outputs[0] == outputs[1] and outputs[0].startswith("man ")
