"""Per-camera 2D marker detections and their JSON file format.

Detections file (JSON; pixels as everywhere in finepose: ``(u, v) = (column, row)``,
the centre of the top-left pixel is ``(0, 0)``)::

    {
      "format": "finepose-detections",
      "version": 1,
      "rig": "seed000-pair",                      # optional, informative
      "cameras": [
        {"name": "cam0",                           # must match a camera of the rig
         "detections": [
           {"u": 2741.203, "v": 1790.551,          # required, px
            "sigma_px": 0.05,                      # optional isotropic centre σ, px
            "cov_px2": [[0.0025, 0], [0, 0.0025]], # optional full 2×2 covariance, px² (wins over sigma_px)
            "diameter_px": 35.2,                   # optional apparent marker diameter, px
            "label": 7}                            # optional known identity (-1 or absent: unknown)
         ]},
        {"name": "cam1", "detections": [...]}
      ]
    }

Cameras of the rig that are absent from the file have no detections. A detection
with neither ``sigma_px`` nor ``cov_px2`` gets the file-level ``"sigma_px"`` (if any)
or the reader's default.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import FileFormatError, InputError, ShapeError
from ..utils import readonly

__all__ = ["Detections", "FORMAT"]

FORMAT = "finepose-detections"


def _ro(a):
    return readonly(a)


@dataclass(frozen=True)
class Detections:
    """2D marker centres seen by each camera of a rig (unlabelled unless ``labels`` say otherwise).

    Attributes
    ----------
    camera_names : tuple of str
        One name per camera, in rig order.
    uv : tuple of (n_c, 2) float
        Pixel centres per camera.
    cov : tuple of (n_c, 2, 2) float
        Centre covariances per camera, px².
    diameter_px : tuple of (n_c,) float
        Apparent diameters per camera, px; NaN where unknown.
    labels : tuple of (n_c,) int
        Known marker identities, -1 where unknown.
    """

    camera_names: tuple
    uv: tuple
    cov: tuple
    diameter_px: tuple
    labels: tuple

    @classmethod
    def from_arrays(cls, camera_names, uv, *, sigma_px=0.05, cov=None, diameter_px=None, labels=None) -> "Detections":
        """Build from per-camera arrays.

        Parameters
        ----------
        camera_names : sequence of str, length C
        uv : sequence of (n_c, 2) float, px
        sigma_px : float or sequence of (n_c,) float
            Isotropic centre σ per detection (ignored where ``cov`` is given).
        cov : sequence of (n_c, 2, 2) float, optional, px²
        diameter_px, labels : sequence of (n_c,) arrays, optional
        """
        names = tuple(str(n) for n in camera_names)
        C = len(names)
        if len(uv) != C:
            raise ShapeError(f"uv: expected {C} per-camera arrays (one per camera name), got {len(uv)}")
        uvs, covs, dias, labs = [], [], [], []
        for c in range(C):
            a = np.asarray(uv[c], dtype=np.float64).reshape(-1, 2) if np.size(uv[c]) else np.zeros((0, 2))
            if not np.all(np.isfinite(a)):
                raise ShapeError(f"uv[{c}] ({names[c]}): contains NaN or infinite values")
            n = a.shape[0]
            if cov is not None and cov[c] is not None:
                k = np.asarray(cov[c], dtype=np.float64).reshape(-1, 2, 2)
                if k.shape[0] != n:
                    raise ShapeError(f"cov[{c}] ({names[c]}): expected ({n}, 2, 2), got {k.shape}")
            else:
                sc = sigma_px[c] if isinstance(sigma_px, (list, tuple)) else sigma_px
                s = np.broadcast_to(np.asarray(sc, dtype=np.float64), (n,))
                if np.any(~np.isfinite(s)) or np.any(s <= 0):
                    raise InputError(f"sigma_px ({names[c]}): centre σ must be positive pixels")
                k = (s**2)[:, None, None] * np.eye(2)
            if n and (np.any(np.linalg.det(k) <= 0) or np.any(k[:, 0, 0] <= 0)):
                raise InputError(f"cov ({names[c]}): centre covariances must be positive definite")
            d = np.full(n, np.nan) if diameter_px is None or diameter_px[c] is None else np.asarray(diameter_px[c], float).reshape(n)
            lab = np.full(n, -1, dtype=int) if labels is None or labels[c] is None else np.asarray(labels[c], int).reshape(n)
            uvs.append(_ro(a))
            covs.append(_ro(k))
            dias.append(_ro(d))
            labs.append(_ro(lab))
        return cls(names, tuple(uvs), tuple(covs), tuple(dias), tuple(labs))

    @property
    def n_cameras(self) -> int:
        return len(self.camera_names)

    @property
    def counts(self) -> list[int]:
        """Number of detections per camera."""
        return [u.shape[0] for u in self.uv]

    def for_rig(self, rig) -> "Detections":
        """Reorder to the rig's camera order; rig cameras missing here get no detections."""
        names = rig.names
        unknown = [n for n in self.camera_names if n not in names]
        if unknown:
            raise InputError(
                f"detections name camera(s) {unknown} that the rig does not have. Choose from: "
                + ", ".join(repr(n) for n in names)
            )
        pos = {n: i for i, n in enumerate(self.camera_names)}
        uv, cov, dia, lab = [], [], [], []
        for n in names:
            if n in pos:
                i = pos[n]
                uv.append(self.uv[i]), cov.append(self.cov[i]), dia.append(self.diameter_px[i]), lab.append(self.labels[i])
            else:
                uv.append(_ro(np.zeros((0, 2)))), cov.append(_ro(np.zeros((0, 2, 2))))
                dia.append(_ro(np.zeros(0))), lab.append(_ro(np.zeros(0, dtype=int)))
        return Detections(tuple(names), tuple(uv), tuple(cov), tuple(dia), tuple(lab))

    # ----------------------------------------------------------------- JSON
    def to_dict(self, *, rig_name: str | None = None) -> dict:
        cams = []
        for c, name in enumerate(self.camera_names):
            dets = []
            for k in range(self.uv[c].shape[0]):
                S = self.cov[c][k]
                d = {"u": float(self.uv[c][k, 0]), "v": float(self.uv[c][k, 1])}
                if abs(S[0, 1]) < 1e-300 and abs(S[0, 0] - S[1, 1]) <= 1e-12 * S[0, 0]:
                    d["sigma_px"] = float(np.sqrt(S[0, 0]))
                else:
                    d["cov_px2"] = S.tolist()
                if np.isfinite(self.diameter_px[c][k]):
                    d["diameter_px"] = float(self.diameter_px[c][k])
                if self.labels[c][k] >= 0:
                    d["label"] = int(self.labels[c][k])
                dets.append(d)
            cams.append({"name": name, "detections": dets})
        out = {"format": FORMAT, "version": 1}
        if rig_name:
            out["rig"] = rig_name
        out["cameras"] = cams
        return out

    @classmethod
    def from_dict(cls, data, *, source: str = "<dict>", default_sigma_px: float = 0.1) -> "Detections":
        def fail(msg):
            raise FileFormatError(f"{source}: {msg}")

        if not isinstance(data, dict) or data.get("format") != FORMAT:
            fail(f"not a detections file (expected \"format\": \"{FORMAT}\")")
        if data.get("version", 1) != 1:
            fail(f"unsupported version {data.get('version')!r} (this finepose reads version 1)")
        fsig = data.get("sigma_px", default_sigma_px)
        cams = data.get("cameras")
        if not isinstance(cams, list):
            fail("needs a list 'cameras'")
        names, uv, cov, dia, lab = [], [], [], [], []
        for n, cam in enumerate(cams):
            if not isinstance(cam, dict) or "name" not in cam:
                fail(f"cameras[{n}]: needs a 'name'")
            dets = cam.get("detections", [])
            u, k, d, l = [], [], [], []
            for m, det in enumerate(dets):
                where = f"cameras[{n}] ({cam['name']}) detection {m}"
                try:
                    u.append([float(det["u"]), float(det["v"])])
                    if "cov_px2" in det:
                        S = np.asarray(det["cov_px2"], dtype=np.float64)
                        if S.shape != (2, 2):
                            fail(f"{where}: cov_px2 must be 2×2, got shape {S.shape}")
                    else:
                        s = float(det.get("sigma_px", fsig))
                        S = np.eye(2) * s * s
                    k.append(S)
                    d.append(float(det.get("diameter_px", np.nan)))
                    l.append(int(det.get("label", -1)))
                except KeyError as exc:
                    fail(f"{where}: missing key {exc.args[0]!r}")
                except (TypeError, ValueError) as exc:
                    fail(f"{where}: {exc}")
            names.append(str(cam["name"]))
            uv.append(np.array(u).reshape(-1, 2))
            cov.append(np.array(k).reshape(-1, 2, 2))
            dia.append(np.array(d))
            lab.append(np.array(l, dtype=int))
        if len(set(names)) != len(names):
            fail(f"camera names repeat: {names}")
        try:
            return cls.from_arrays(names, uv, cov=cov, diameter_px=dia, labels=lab)
        except (ShapeError, InputError) as exc:
            fail(str(exc))

    def save(self, path, *, rig_name: str | None = None) -> Path:
        path = Path(path)
        path.write_text(json.dumps(self.to_dict(rig_name=rig_name), indent=1) + "\n")
        return path

    @classmethod
    def load(cls, path, *, default_sigma_px: float = 0.1) -> "Detections":
        path = Path(path)
        if not path.exists():
            raise FileFormatError(f"detections file {path}: does not exist")
        try:
            data = json.loads(path.read_text())
        except json.JSONDecodeError as exc:
            raise FileFormatError(f"detections file {path}: not valid JSON: {exc}") from None
        return cls.from_dict(data, source=f"detections file {path}", default_sigma_px=default_sigma_px)
