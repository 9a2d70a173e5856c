"""The courtyard as real cameras give it (tools/degrade_fixture.py: JPEG, noise, auto white balance and
exposure, wind shake, a surveyed pose off by up to 0.5 deg), run with ``[camera] stabilize`` and
``refine_pose``, against the path tracer's truth (degraded alike)."""

import sys
from pathlib import Path

import pytest

from sunlit.evaluate import run_eval
from sunlit.scene import load_scene

pytestmark = pytest.mark.slow
REPO = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize("preset", ["mild", "harsh"])
def test_degraded_courtyard_with_stabilize_and_refine_pose(tmp_path, courtyard, preset):
    sys.path.insert(0, str(REPO / "tools"))
    import degrade_fixture

    bundle = tmp_path / preset
    degrade_fixture.degrade(courtyard, bundle, degrade_fixture.PRESETS[preset], seed=0)
    toml = (bundle / "scene.toml").read_text()
    (bundle / "scene.toml").write_text(toml.replace('transfer = "srgb"', 'transfer = "srgb"\nstabilize = true\n'
                                                                          'refine_pose = true'))
    result = run_eval(load_scene(bundle), tmp_path / "out", progress=False)
    light, comp = result["light"], result["composite"]["median"]
    e = light["median_rel_error"]
    statuses = [f["status"] for f in light["per_frame"]]
    gain = comp["sunlit"]["psnr_region"] - comp["baseline"]["psnr_region"]
    print(f"{preset}: median Pa {e['ambient']:.4f}, Pd {e['direct']:.4f}, Pd/Pa {e['ratio']:.4f}; "
          f"{statuses.count('ok')} of {len(statuses)} frames ok; composite over the changed region "
          f"{comp['sunlit']['psnr_region']:.2f} dB ({gain:.2f} dB over doing nothing), worst frame "
          f"{comp['min_psnr_region']:.2f} dB")
    assert e["ratio"] <= 0.05 and e["ambient"] <= 0.05 and e["direct"] <= 0.05
    assert statuses.count("ok") == len(statuses)
    assert comp["sunlit"]["psnr_region"] >= 32.0 and gain >= 7.0
