"""Where does a deraining model lose on real rain? Takes the held-out clip's rainify rain apart into its
atmosphere (overcast, wet road, veil) and its streaks (re-drawn with the recorded weather), adds the
2-D streak filter and its affine part alone, and scores the model's input and output on each against
the clean frame (onnxruntime, the contract's 256x256 frame).

    .venv/bin/python scripts/real_rain_parts.py [MODEL.onnx] [EVERY]   # defaults: models/derain.onnx 10

Streaks alone are rainify's own rain in sunshine (`rainify_frame(..., with_atmosphere=False)`: the
recorded weather's drops, tinted by its light, over the clean frame's own light); the drops are a new
draw, so the parts are close to, not exactly, the recorded rain.
"""

import sys

import numpy as np
import onnxruntime as ort

from derain import contract
from derain.data import layout
from derain.experiments.real import streak_filter_rain
from derain.experiments.steering import image_scores
from derain.sim import rain
from derain.sim import rainify as rz

model = sys.argv[1] if len(sys.argv) > 1 else "models/derain.onnx"
every = int(sys.argv[2]) if len(sys.argv) > 2 else 10
sess = ort.InferenceSession(model)
inp = sess.get_inputs()[0].name


def run(img):
    return contract.output_to_image(sess.run(None, {inp: contract.frame_tensor(img)[None]})[0][0])


def sc(a, b):
    scores = image_scores(a, b)
    return np.array([scores["psnr"], scores["ssim"]])


rec = layout.Recording.open("data/real-test")  # derain data rainify ... --out data/real-test --seed 1
town = rec.meta["splits"]["train"][0]
seq = rec.meta["sequences"][town]
cam = rz.CameraModel(**seq["camera"])
rows = {}
for level in ("light_rain", "heavy_rain"):
    w = seq["weathers"][level]
    weather = rain.Weather(
        **{**w, "drop_diameter_mm": tuple(w["drop_diameter_mm"]), "wind_mps": tuple(w["wind_mps"])}
    )
    for rec_ in rec.frames(town)[::every]:
        clean_full = rec.load_image(town, "clear", rec_.frame)
        clean = contract.prepare_frame(clean_full)
        rng = np.random.default_rng([7, rec_.frame])
        atm = (
            (np.clip(rz.atmosphere(clean_full.astype(np.float32) / 255.0, weather, cam), 0, 1) * 255)
            .round()
            .astype(np.uint8)
        )
        only_streaks = rz.rainify_frame(clean_full, weather, cam, rng, with_atmosphere=False)
        cases = {
            "full": contract.prepare_frame(rec.load_image(town, level, rec_.frame)),
            "atmosphere": contract.prepare_frame(atm),
            "streaks": contract.prepare_frame(only_streaks),
        }
        if level == "light_rain":
            cases["filter"] = streak_filter_rain(clean, np.random.default_rng([1, rec_.frame]))
            img = clean.astype(np.float32) / 255.0
            cases["filter_affine_only"] = (np.clip(0.85 * img + 0.06, 0, 1) * 255).round().astype(np.uint8)
            cases["clean"] = clean
        for name, image in cases.items():
            out = run(image)
            r = rows.setdefault(f"{level}:{name}", [])
            r.append(np.concatenate([sc(image, clean), sc(out, clean)]))
print(f"model {model}")
print(f"{'case':34s} input PSNR/SSIM   output PSNR/SSIM")
for k, v in rows.items():
    m = np.mean(v, axis=0)
    print(f"{k:34s} {m[0]:6.2f} / {m[1]:.3f}   {m[2]:6.2f} / {m[3]:.3f}")
