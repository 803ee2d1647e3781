"""scripts/setup.sh picks the CPU torch build unless CUDA is asked for (run against a stand-in python3)."""

from __future__ import annotations

import subprocess
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
CPU_INDEX = "--index-url https://download.pytorch.org/whl/cpu"

FAKE_PYTHON = """#!/bin/sh
echo "$*" >> "$FAKE_LOG"
case "$*" in
  "-c import torch") exit 1 ;;
  *--no-index*) [ "$FAKE_LOCAL_WHEEL" = 1 ] && exit 0 || exit 1 ;;
esac
exit 0
"""


def _setup(
    tmp_path: Path,
    *,
    gpu: bool = False,
    local_wheel: bool = False,
    system: str = "Linux",
    cuda: str | None = None,
) -> list[str]:
    """The pip commands setup.sh runs (no torch installed) with the given machine."""
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir(parents=True)
    stand_ins = {"python3": FAKE_PYTHON, "uname": f"#!/bin/sh\necho {system}\n"}
    if gpu:
        stand_ins["nvidia-smi"] = "#!/bin/sh\necho 'GPU 0: NVIDIA H100'\n"
    for name, text in stand_ins.items():
        (bin_dir / name).write_text(text)
        (bin_dir / name).chmod(0o755)
    log = tmp_path / "calls.log"
    env = {
        "PATH": f"{bin_dir}:/usr/bin:/bin",
        "FAKE_LOG": str(log),
        "FAKE_LOCAL_WHEEL": "1" if local_wheel else "0",
        "BIM_ALIGN_SKIP_APT": "1",
        "HOME": str(tmp_path),
    }
    if cuda is not None:
        env["BIM_ALIGN_CUDA"] = cuda
    if not gpu and any(Path(d, "nvidia-smi").exists() for d in ("/usr/bin", "/bin")):
        pytest.skip("this machine has a real nvidia-smi on the system path")  # pragma: no cover
    r = subprocess.run(
        ["bash", str(REPO / "scripts" / "setup.sh")],
        env=env,
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )
    assert r.returncode == 0, r.stderr
    return [line for line in log.read_text().splitlines() if "pip install" in line and "torch" in line]


def test_a_cuda_default_machine_gets_the_cpu_build_explicitly(tmp_path) -> None:
    calls = _setup(tmp_path)
    assert calls[-1].startswith("-m pip install -q " + CPU_INDEX) and "torch>=2.2,<2.15" in calls[-1]


def test_the_local_cpu_wheel_is_taken_first(tmp_path) -> None:
    calls = _setup(tmp_path, local_wheel=True)
    assert calls == [
        "-m pip install -q --no-index --no-deps torch==2.13.0",
        "-m pip install -q torch==2.13.0",
    ]


@pytest.mark.parametrize("kw", [{"gpu": True}, {"cuda": "1"}], ids=["nvidia-smi", "BIM_ALIGN_CUDA=1"])
def test_cuda_when_asked_for_or_a_gpu_is_seen(tmp_path, kw) -> None:
    calls = _setup(tmp_path, local_wheel=True, **kw)
    assert calls == [
        "-m pip install -q torch>=2.2,<2.15"
    ]  # PyPI's default build, no CPU index, no local wheel


def test_cuda_off_wins_over_a_gpu_and_other_systems_use_pypi(tmp_path) -> None:
    calls = _setup(tmp_path / "a", gpu=True, cuda="0")
    assert CPU_INDEX in calls[-1]
    assert _setup(tmp_path / "b", system="Darwin") == [
        "-m pip install -q --no-index --no-deps torch==2.13.0",
        "-m pip install -q torch>=2.2,<2.15",
    ]
