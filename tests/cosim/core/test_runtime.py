import subprocess
import sys

PROGRAM = """
import torch
from cosim.core.runtime import flush_denormals
flush_denormals()
torch.set_num_threads(2)
tiny = torch.full((512, 512), 1e-39)          # denormal in float32
print(float((tiny @ torch.eye(512)).abs().max()), float((tiny * 1.0).abs().max()))
"""


def test_denormals_are_zero_in_the_main_thread_and_the_workers():
    out = subprocess.run([sys.executable, "-c", PROGRAM], capture_output=True, text=True, check=True,
                         timeout=120)
    product, scaled = map(float, out.stdout.split())
    assert product == 0.0 and scaled == 0.0


def test_without_the_setting_denormals_survive():
    plain = PROGRAM.replace("flush_denormals()\n", "")
    out = subprocess.run([sys.executable, "-c", plain], capture_output=True, text=True, check=True,
                         timeout=120)
    product, scaled = map(float, out.stdout.split())
    assert scaled > 0.0 and product > 0.0


def test_the_cli_hands_ieee_arithmetic_back_to_an_in_process_caller(tmp_path):
    import torch

    from cosim.cli import main

    assert main(["validate", str(tmp_path / "missing.yaml")]) == 2
    assert float(torch.tensor([1e-39]) * 1.0) > 0.0    # denormals exist again in this thread
