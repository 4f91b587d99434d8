"""int8 vs fp32 on real photographs (scikit-image's astronaut, coffee, chelsea, rocket), whole image as
the region: embedding cosine and |delta p_pos| over the four state changes. Reported, not asserted.

Random weights: with random text embeddings p_pos stays near 0.5, so |delta p_pos| is smaller than
it would be with pretrained weights; the cosine is the more telling number.
"""

from __future__ import annotations

import numpy as np

from .framepath import PROMPTS

PHOTOS = ("astronaut", "coffee", "chelsea", "rocket")


def test_int8_vs_fp32_on_photographs(bench_model, bench_results):
    import cv2
    from skimage import data

    from cookstate.runtime.towers.framepath import Model
    from cookstate.runtime.towers.preprocess import full_region

    fp32 = Model(bench_model, precision="fp32", threads=2)
    int8 = Model(bench_model, precision="int8", threads=2)
    rows = []
    for name in PHOTOS:
        rgb = getattr(data, name)()
        bgr = np.ascontiguousarray(cv2.cvtColor(rgb[..., :3], cv2.COLOR_RGB2BGR))
        region = full_region(bgr.shape[1], bgr.shape[0])
        a = fp32.encode(bgr, [region]).copy()
        b = int8.encode(bgr, [region]).copy()
        cosine = float(np.sum(a * b) / (np.linalg.norm(a) * np.linalg.norm(b)))
        pa = fp32.score_embeddings(a, PROMPTS, [region.name]).p_pos
        pb = int8.score_embeddings(b, PROMPTS, [region.name]).p_pos
        rows.append(
            {
                "image": name,
                "size": f"{bgr.shape[1]}x{bgr.shape[0]}",
                "cosine": cosine,
                "max_abs_delta_p_pos": float(np.max(np.abs(pa - pb))),
                "p_pos_fp32": [round(float(v), 6) for v in pa[0]],
            }
        )
        assert np.isfinite(cosine)
    bench_results["int8_vs_fp32"] = {
        "images": rows,
        "prompts": list(PROMPTS),
        "min_cosine": min(r["cosine"] for r in rows),
        "max_abs_delta_p_pos": max(r["max_abs_delta_p_pos"] for r in rows),
        "logit_scale": fp32.logit_scale,
    }
