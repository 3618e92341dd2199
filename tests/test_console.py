"""The command-line tools end quietly when their reader goes away (``... | head``)."""

import subprocess
import sys

import pytest

_LOUD = "for _ in range(200000): print('row ' * 8)"


@pytest.mark.parametrize("wrapped", [False, True])
def test_a_closed_pipe_ends_a_tool_without_a_traceback(wrapped):
    code = f"from yolov5_coteach.console import run\nrun(lambda: exec({_LOUD!r}))" if wrapped else _LOUD
    p = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    p.stdout.read(100)
    p.stdout.close()  # the reader goes away, as `head` does after its lines
    err = p.stderr.read().decode()
    assert p.wait(timeout=60) == 1
    assert ("Traceback" in err) is not wrapped, err[-500:]  # unwrapped: the BrokenPipeError the wrapper removes


def test_the_tools_main_is_run_through_it():
    from pathlib import Path

    pkg = Path(__file__).resolve().parents[1] / "yolov5_coteach"
    for mod in ("ensemble", "evaluate", "experiments", "label_dataset", "noise", "refine", "review"):
        tail = (pkg / f"{mod}.py").read_text().rpartition('if __name__ == "__main__":')[2]
        assert "from .console import run" in tail and "run(" in tail, mod
