"""timm image backbone returning multi-scale NCHW features."""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

import torch
from torch import nn

from dgfusion.models.config import OWN_BACKBONES


class ImageBackbone(nn.Module):
    """``timm.create_model(name, features_only=True, out_indices=...)``; weights only from a local file.

    ``forward(images (B', 3, H, W)) -> list of (B', C_i, H / r_i, W / r_i)``; Swin's
    NHWC outputs are permuted to NCHW. ``channels`` / ``reductions`` describe the
    levels. Swin models get ``img_size = image_size`` unless given in ``kwargs``.
    """

    def __init__(
        self,
        name: str,
        out_indices: tuple[int, ...],
        image_size: tuple[int, int],
        pretrained_path: str | None = None,
        kwargs: dict[str, Any] | None = None,
    ):
        super().__init__()
        import timm

        extra = {k: tuple(v) if isinstance(v, list) else v for k, v in (kwargs or {}).items()}
        if name.startswith("swin") and "img_size" not in extra:
            extra["img_size"] = tuple(image_size)
        pretrained = pretrained_path is not None
        if pretrained:
            path = Path(pretrained_path)
            if not path.is_file():
                raise FileNotFoundError(f"camera.pretrained_path: no weights file at {pretrained_path!r}")
            # timm's local-file source: filters the classifier, adapts to features_only; never downloads.
            extra["pretrained_cfg_overlay"] = {"file": str(path)}
        # timm passes unknown kwargs to the model's constructor (TypeError) and indexes its stages
        # with out_indices (IndexError): both are config errors here.
        try:
            self.net = timm.create_model(name, pretrained=pretrained, features_only=True, out_indices=out_indices, **extra)
        except RuntimeError as exc:
            if pretrained:
                raise ValueError(f"camera.pretrained_path: {pretrained_path!r} does not fit backbone {name!r}: {exc}") from exc
            raise
        except TypeError as exc:
            raise ValueError(f"camera.backbone_kwargs {kwargs or {}} do not fit backbone {name!r}: {exc}") from exc
        except IndexError as exc:
            raise ValueError(
                f"camera.out_indices {tuple(out_indices)} or camera.backbone_kwargs {kwargs or {}} "
                f"do not fit backbone {name!r}: {exc}"
            ) from exc
        self.channels: list[int] = list(self.net.feature_info.channels())
        self.reductions: list[int] = list(self.net.feature_info.reduction())
        fmt = getattr(self.net, "output_fmt", "NCHW")
        self.nhwc = str(getattr(fmt, "value", fmt)) == "NHWC"

    def forward(self, images: torch.Tensor) -> list[torch.Tensor]:
        feats = self.net(images)
        if self.nhwc:
            feats = [f.permute(0, 3, 1, 2).contiguous() for f in feats]
        return feats


def build_image_backbone(
    name: str, out_indices: tuple[int, ...], image_size: tuple[int, int], pretrained_path: str | None, kwargs: dict[str, Any] | None
) -> nn.Module:
    """Our Swin (``name`` in :data:`~dgfusion.models.config.OWN_BACKBONES`) or a timm backbone.

    Both expose ``channels``, ``reductions`` and ``forward(images) -> list of NCHW maps``.
    Our Swin takes ``drop_path_rate`` from ``kwargs`` and reports the weights it loaded
    (``load_report``, also logged).
    """
    from dgfusion.models.camera.swin import SwinTransformer, load_swin_weights

    if name not in OWN_BACKBONES:
        return ImageBackbone(name, out_indices, image_size, pretrained_path, kwargs)
    extra = dict(kwargs or {})
    rate = extra.pop("drop_path_rate", 0.0)
    if extra:
        raise ValueError(f"camera.backbone_kwargs {kwargs}: {name!r} takes only drop_path_rate")
    model = SwinTransformer(OWN_BACKBONES[name], tuple(out_indices), float(rate))
    model.load_report = None
    if pretrained_path is not None:
        model.load_report = load_swin_weights(model, pretrained_path)
        logging.getLogger("dgfusion").info(model.load_report.summary())
    return model

