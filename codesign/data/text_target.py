"""Text targets: the words a DB text detector finds on an object's own texture, as a UV-space mask.

``[frames] target_mask = "text:N"`` makes the target of a scene the ``N`` largest words that the scene's
estimator (a DB-style text detector card, ``[output] regions = "db"``) finds on the mesh's texture image, the
flat label as printed: the texture is resized to ``size`` and run through the card; DB's regions (pixels
above the region threshold whose mean reaches the box threshold) are ranked by the area of their boxes; the
``N`` largest regions' pixels form the mask. :class:`~codesign.data.frames.TextureRegion` then projects it into
every frame, and each frame is scored by whether the detector finds every one of those words again
(:func:`codesign.metrics.task_scores`). Nothing is stored: the mask is made from the texture and the model.
"""

from __future__ import annotations

import numpy as np
import torch
from PIL import Image

from codesign.errors import InputError

__all__ = ["text_target_mask"]


@torch.no_grad()
def text_target_mask(texture: Image.Image, estimator, words: int = 3, size: int = 2048) -> tuple[Image.Image, list]:
    """(mask image, boxes of the kept words in the ``size``-px texture) for the ``words`` largest DB regions."""
    from scipy import ndimage

    from codesign.adapters.card import RegionSpec
    from codesign.metrics import db_regions

    spec = estimator.card.output.regions
    if estimator.task != "segmentation" or spec is None:
        raise InputError(f"a text target needs a text detector card (task = 'segmentation', [output] regions = 'db'); "
                         f"{estimator.card.label} is not one")
    spec = RegionSpec(spec.region_threshold, spec.box_threshold, 0.0)
    tex = texture.convert("RGB").resize((size, size), Image.LANCZOS)
    x = torch.from_numpy(np.asarray(tex, np.float32) / 255.0).permute(2, 0, 1)[None]
    p = estimator(x)[0].float()
    boxes = db_regions(p, spec)
    if boxes.shape[0] == 0:
        raise InputError(f"the text detector {estimator.card.label} finds no text on the object's texture")
    area = (boxes[:, 2] - boxes[:, 0]) * (boxes[:, 3] - boxes[:, 1])
    keep = boxes[area.argsort(descending=True)[:words]]
    on = p.numpy() > spec.region_threshold
    lab, _ = ndimage.label(on, structure=np.ones((3, 3)))
    mask = np.zeros_like(on)
    for x0, y0, x1, y1 in keep.round().long().tolist():
        sub = lab[y0:y1, x0:x1]
        ids = np.unique(sub[sub > 0])
        mask[y0:y1, x0:x1] |= np.isin(sub, ids)
    return Image.fromarray((mask * 255).astype(np.uint8)), keep.round().long().tolist()
