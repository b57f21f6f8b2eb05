"""Regenerate the documentation figures (README and docs/): python docs/make_figures.py (writes docs/images/*.png)."""
from __future__ import annotations

import os

import imageio.v3 as iio
import numpy as np

import jaxshade as js

OUT = os.path.join(os.path.dirname(__file__), "images")


def to8(img):
    return (np.clip(np.asarray(img), 0, 1) * 255 + 0.5).astype(np.uint8)


def label(img, text):
    from PIL import Image, ImageDraw

    im = Image.fromarray(img)
    d = ImageDraw.Draw(im)
    d.rectangle([0, 0, 8 + 7 * len(text), 16], fill=(255, 255, 255))
    d.text((4, 3), text, fill=(0, 0, 0))
    return np.asarray(im)


def main():
    os.makedirs(OUT, exist_ok=True)
    cat = js.cat_scene((512, 512))
    crop = (slice(30, 350), slice(180, 420))
    tiles = [label(to8(js.render(cat, shader=sh))[crop], sh) for sh in ("flat", "gouraud", "phong", "texture")]
    default = js.default_scene((320, 320))
    tiles.append(label(to8(js.render(default, shader="texture"))[:, 40:280].copy(), "default scene"))
    iio.imwrite(os.path.join(OUT, "hero.png"), np.concatenate(tiles, axis=1))
    # hard versus soft coverage, with a zoomed edge crop
    small = js.cat_scene((256, 256))
    rows = []
    settings = [("hard", "hard"), ("soft (default): edge", js.Soft()),
                ("blur sigma=1", js.Soft(mode="blur", sigma=1.0)),
                ("blur sigma=3, gamma=0.05", js.Soft(mode="blur", sigma=3.0, gamma=0.05))]
    for name, cov in settings:
        img = to8(js.render(small, coverage=cov))
        full = img[15:175, 90:210]
        zoom = np.kron(img[60:100, 150:190], np.ones((4, 4, 1), np.uint8))[:160, :160]
        rows.append(np.concatenate([label(full, name), zoom], axis=1))
    iio.imwrite(os.path.join(OUT, "coverage.png"), np.concatenate(rows, axis=1))
    print("wrote", os.listdir(OUT))


if __name__ == "__main__":
    main()
