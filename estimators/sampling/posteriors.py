"""The batched log posteriors the ensemble samples: :class:`PosePosterior` and :class:`LatentPosterior`.

Both are :class:`BatchedPosterior` s: ``log_prob(theta (M, n), frames (M,)) -> (M,)`` over the ``T``
independent frames, float64 torch, differentiable (the mode search uses the gradient).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import replace
from typing import TYPE_CHECKING, Any

import numpy as np
import torch

from skeleton import forward_kinematics
from skeleton.rotations import axis_angle_to_matrix

from .model_error import ModelErrorCovariance
from .options import MODEL_ERRORS, NOISE_MODELS, PosePosteriorOptions

if TYPE_CHECKING:
    from hgplvm import HGPLVM

    from ..dog import DogModel


__all__ = ["BatchedPosterior", "PosePosterior", "LatentPosterior"]

_DT = torch.float64


def _psd_sqrt(C: torch.Tensor) -> torch.Tensor:
    """A square root ``L`` with ``L L^T = C`` of symmetric PSD matrices (..., k, k) (eigenvalues clipped at 0)."""
    w, V = torch.linalg.eigh(C)
    return V * w.clamp_min(0.0).sqrt()[..., None, :]


class BatchedPosterior:
    """A batched log posterior over ``T`` frames: ``log_prob(theta (M, n), frames (M,)) -> (M,)``."""

    names: tuple[str, ...]
    num_frames: int

    @property
    def ndim(self) -> int:
        return len(self.names)

    def log_prob(self, theta: torch.Tensor, frames: torch.Tensor) -> torch.Tensor:  # pragma: no cover
        raise NotImplementedError

    def log_prob_numpy(self, theta: np.ndarray, frames: np.ndarray) -> np.ndarray:
        """Float64, no gradients; non-finite values become ``-inf``."""
        with torch.no_grad():
            lp = self.log_prob(torch.as_tensor(theta, dtype=_DT), torch.as_tensor(frames, dtype=torch.int64))
        out = lp.detach().cpu().numpy().astype(np.float64)
        return np.where(np.isfinite(out), out, -np.inf)


def _check_pose_options(o: PosePosteriorOptions) -> None:
    if o.free not in ("root", "all"):
        raise ValueError(f"free must be 'root' or 'all', got {o.free!r}")
    if o.rotation not in ("yaw", "full", "fixed"):
        raise ValueError(f"rotation must be 'yaw', 'full' or 'fixed', got {o.rotation!r}")
    if o.tree_variance not in ("exact", "map"):
        raise ValueError(f"tree_variance must be 'exact' or 'map', got {o.tree_variance!r}")
    if o.noise not in NOISE_MODELS:
        raise ValueError(f"noise must be one of {NOISE_MODELS}, got {o.noise!r}")
    if o.noise == "student_t" and not o.df > 0:
        raise ValueError(f"df must be positive, got {o.df}")


def _check_observations(joints: Any, weights: Any, sk: Any) -> tuple[np.ndarray, np.ndarray]:
    """Joints (T, P, 3) and weights (T, P) as float64, checked against the skeleton and each other."""
    X = np.asarray(joints, dtype=np.float64)
    if X.ndim == 2:
        X = X[None]
    J, E = sk.num_joints, sk.num_end_sites
    if X.ndim != 3 or X.shape[-1] != 3 or X.shape[1] not in (J, J + E):
        raise ValueError(f"joints must be (T, P, 3) with P = {J} or {J + E}, got {X.shape}")
    T, P = X.shape[:2]
    W = np.asarray(weights, dtype=np.float64)
    if W.shape != (T, P):
        raise ValueError(f"weights must have shape {(T, P)}, got {W.shape}")
    if not np.isfinite(W).all() or (W < 0).any():
        raise ValueError("weights must be finite and non-negative")
    missing = ~np.isfinite(X).all(-1)
    if (W[missing] > 0).any():
        t, j = np.argwhere(missing & (W > 0))[0]
        raise ValueError(f"joint {j} of frame {t} is missing (NaN) but has a positive weight")
    return X, W


class _ModelErrorTerms:
    """The model-error inputs of a pose posterior: its kind (``"none"``, ``"gp"`` or ``"empirical"``) and,
    when empirical, the covariance (3P, 3P), the occluded blocks (P, 3, 3) and the occlusion groups'
    covariances (G, 3P, 3P) with their points (G, P)."""

    def __init__(self, model_error: Any, noise: str, P: int) -> None:
        self.occluded: torch.Tensor | None = None
        self.hidden: torch.Tensor | None = None
        self.hidden_points: torch.Tensor | None = None
        self.cov: torch.Tensor | None = None
        if isinstance(model_error, ModelErrorCovariance):
            if model_error.occluded is not None:
                self.occluded = torch.as_tensor(model_error.occluded, dtype=_DT)
            if model_error.hidden is not None:
                self.hidden = torch.as_tensor(model_error.hidden, dtype=_DT)
                self.hidden_points = torch.as_tensor(np.asarray(model_error.hidden_points, dtype=bool))
            model_error = model_error.covariance
        if not isinstance(model_error, str):
            self.cov = torch.as_tensor(np.asarray(model_error, dtype=np.float64), dtype=_DT)
            model_error = "empirical"
        elif model_error not in MODEL_ERRORS:
            raise ValueError(f"model_error must be one of {MODEL_ERRORS} or a ModelErrorCovariance, "
                             f"got {model_error!r}")
        if model_error != "none" and noise != "gaussian":
            raise ValueError(f"model_error={model_error!r} needs the Gaussian likelihood (noise='gaussian')")
        self.kind: str = model_error
        if self.cov is not None and tuple(self.cov.shape) != (3 * P, 3 * P):
            raise ValueError(f"the model-error covariance must be ({3 * P}, {3 * P}) for {P} points, "
                             f"got {tuple(self.cov.shape)}")
        if self.occluded is not None and tuple(self.occluded.shape) != (P, 3, 3):
            raise ValueError(f"the model error's occluded blocks must be ({P}, 3, 3), got "
                             f"{tuple(self.occluded.shape)}")


class PosePosterior(BatchedPosterior):
    """The pose posterior of ``T`` frames (see :mod:`estimators.sampling`); parameters per frame ``(n,)``.

    Parameters
    ----------
    model
        An :class:`estimators.dog.DogModel` with an H-GPLVM prior (any tree with one root).
    joints : (T, P, 3)
        Camera-space observations, metres; NaN for a missing joint (its weight must be 0).
    weights : (T, P)
        Per-joint weight of the likelihood (0 for missing joints).
    latents : dict str -> (T, q)
        MAP latents of every node (:attr:`estimators.fitting.FitResult.latents`).
    rotation, translation : (T, 3, 3), (T, 3)
        MAP rigid transform (model frame -> camera); the sampled rotation is relative to ``rotation``.
    skeleton
        The skeleton (default the model's; the shape model scales its bones when ``shape_model`` is given).
    shape_model, shape_coefficients : ShapeModel, (K,)
        Sample the shape coefficients too, started at ``shape_coefficients``.
    options
        :class:`~estimators.sampling.PosePosteriorOptions` (``sigma``, ``noise``, ``df``, ``free``,
        ``rotation``: ``"yaw"``, ``"full"`` or ``"fixed"`` (the sampled rotation), ``tree_variance``,
        ``up``, ``model_error``); keyword ``overrides`` replace single fields (``rotation_mode`` is
        accepted for ``rotation``).
    """

    def __init__(self, model: DogModel, joints: Any, weights: Any, latents: Mapping[str, Any], rotation: Any,
                 translation: Any, *, skeleton: Any = None, shape_model: Any = None,
                 shape_coefficients: Any = None, options: PosePosteriorOptions | None = None,
                 **overrides: Any) -> None:
        from hgplvm import HGPLVM

        if "rotation_mode" in overrides:
            overrides["rotation"] = overrides.pop("rotation_mode")
        o = replace(options or PosePosteriorOptions(), **overrides)
        if not isinstance(model.prior, HGPLVM):
            raise ValueError(f"the pose posterior needs an H-GPLVM prior, got {type(model.prior).__name__}")
        _check_pose_options(o)
        self.model, self.prior, self.layout = model, model.prior, model.layout
        self.free, self.rotation_mode, self.tree_variance = o.free, o.rotation, o.tree_variance
        self.noise, self.df = o.noise, float(o.df)
        self.sk = model.skeleton if skeleton is None else skeleton
        X, W = _check_observations(joints, weights, self.sk)
        T, P = X.shape[:2]
        self.num_frames, self.num_points = T, P
        self._me = _ModelErrorTerms(o.model_error, o.noise, P)
        self.model_error = self._me.kind
        self._lin: dict[str, torch.Tensor] | None = None  # the linearisation of model_error="gp"
        self.sites = P > self.sk.num_joints
        self.y = torch.as_tensor(np.nan_to_num(X, nan=0.0), dtype=_DT)
        self.w = torch.as_tensor(W, dtype=_DT)
        self.sigma = self._noise_scale(o.sigma)
        self.R0 = torch.as_tensor(np.asarray(rotation, dtype=np.float64).reshape(T, 3, 3), dtype=_DT)
        self.t0 = torch.as_tensor(np.asarray(translation, dtype=np.float64).reshape(T, 3), dtype=_DT)
        u = torch.as_tensor(np.asarray(o.up, dtype=np.float64).reshape(3), dtype=_DT)
        if not float(u.norm()) > 0:
            raise ValueError(f"up must be a non-zero 3-vector, got {o.up}")
        self.u = u / u.norm()
        self._set_latents(latents)
        self.shape_model = shape_model
        self.offsets = torch.as_tensor(self.sk.offsets.copy(), dtype=_DT)
        self.site_offsets = torch.as_tensor(self.sk.end_site_offsets.copy(), dtype=_DT)
        self._set_parameters(shape_coefficients)
        self._const = self._log_const()

    def _noise_scale(self, sigma: Any) -> torch.Tensor:
        sig = np.broadcast_to(np.asarray(sigma, dtype=np.float64), (3,)).copy()
        if not (np.isfinite(sig).all() and (sig > 0).all()):
            raise ValueError(f"sigma must be positive (m, per axis), got {sigma}")
        return torch.as_tensor(sig, dtype=_DT)

    def _set_latents(self, latents: Mapping[str, Any]) -> None:
        """The decoder of the sampled latents and the MAP latents ``z0`` of every frame."""
        from ..decoding import TreeDecoder

        T = self.num_frames
        self.decoder = TreeDecoder(self.prior, self.free, prior_variance="reference")
        self.root = self.decoder.root
        missing_nodes = [n for n in self.decoder.dims if n not in latents]
        if missing_nodes:
            raise ValueError(f"latents lack the nodes {missing_nodes} (free={self.free!r})")
        self.z0 = {n: torch.as_tensor(np.asarray(latents[n], dtype=np.float64).reshape(T, -1), dtype=_DT)
                   for n in self.decoder.dims}
        for n, v in self.z0.items():
            if v.shape[1] != self.decoder.dims[n]:
                raise ValueError(f"latent of node {n!r} must be (T, {self.decoder.dims[n]}), got {tuple(v.shape)}")
        if self.free == "all" and self.tree_variance == "map":
            self.decoder.set_reference(self.z0)

    def _set_parameters(self, shape_coefficients: Any) -> None:
        """The parameter layout: latents, rotation, translation, shape coefficients (and their names)."""
        names: list[str] = []
        for n, q in self.decoder.dims.items():
            names += [f"{n}[{k}]" for k in range(q)]
        self.nlat = len(names)
        mode = self.rotation_mode
        self.nrot = {"yaw": 1, "full": 3, "fixed": 0}[mode]
        names += {"yaw": ["yaw"], "full": ["rot_x", "rot_y", "rot_z"], "fixed": []}[mode]
        self.ntr = 0 if mode == "fixed" else 3
        names += ["t_x", "t_y", "t_z"][: self.ntr]
        self.nshape = 0
        self.c0 = None
        if self.shape_model is not None:
            self.nshape = int(self.shape_model.num_components)
            c0 = np.zeros(self.nshape) if shape_coefficients is None else np.asarray(shape_coefficients, float)
            if c0.shape != (self.nshape,):
                raise ValueError(f"shape_coefficients must have shape ({self.nshape},), got {c0.shape}")
            self.c0 = c0
            names += [f"shape[{k}]" for k in range(self.nshape)]
        self.names = tuple(names)

    def _log_const(self) -> float:
        """The per-joint normalising constant of the likelihood (per unit weight)."""
        if self.noise == "gaussian":
            return -(float(torch.log(self.sigma).sum()) + 1.5 * math.log(2 * math.pi))
        nu = self.df
        return (math.lgamma((nu + 3) / 2) - math.lgamma(nu / 2) - 1.5 * math.log(nu * math.pi)
                - float(torch.log(self.sigma).sum()))

    # ---------------------------------------------------------------- packing
    def start(self) -> np.ndarray:
        """``(T, n)`` the parameters of the given MAP."""
        parts = [self.z0[n] for n in self.decoder.dims]
        T = self.num_frames
        parts.append(torch.zeros(T, self.nrot, dtype=_DT))
        if self.ntr:
            parts.append(self.t0)
        if self.nshape:
            assert self.c0 is not None
            parts.append(torch.as_tensor(np.broadcast_to(self.c0, (T, self.nshape)).copy(), dtype=_DT))
        return torch.cat(parts, 1).numpy()

    def unpack(self, theta: torch.Tensor, frames: torch.Tensor):
        """Latents dict, rotation (M, 3, 3), translation (M, 3), shape coefficients (M, K) or None."""
        z, s = {}, 0
        for n, q in self.decoder.dims.items():
            z[n] = theta[:, s:s + q]
            s += q
        R0 = self.R0[frames]
        if self.rotation_mode == "yaw":
            R = axis_angle_to_matrix(theta[:, s:s + 1] * self.u) @ R0
        elif self.rotation_mode == "full":
            R = axis_angle_to_matrix(theta[:, s:s + 3]) @ R0
        else:
            R = R0
        s += self.nrot
        t = theta[:, s:s + 3] if self.ntr else self.t0[frames]
        s += self.ntr
        c = theta[:, s:s + self.nshape] if self.nshape else None
        return z, R, t, c

    def _tree_log_prior(self, z: dict[str, torch.Tensor], frames: torch.Tensor) -> torch.Tensor:
        if self.free == "root" or self.tree_variance == "map":
            dec = self.decoder.subset(frames) if self.free == "all" else self.decoder
            return -dec.neg_log_prior(z)
        return self.prior.latent_log_prior(z)

    def joints(self, theta: Any, frames: Any) -> torch.Tensor:
        """``(M, P, 3)`` camera-space joints of parameters ``theta`` (M, n) of frames ``frames`` (M,)."""
        theta = torch.as_tensor(theta, dtype=_DT)
        frames = torch.as_tensor(frames, dtype=torch.int64)
        z, R, t, c = self.unpack(theta, frames)
        return self._points(z, R, t, c)

    def _points(self, z, R, t, c) -> torch.Tensor:
        return self._points_from_features(self.decoder.features(z), R, t, c)

    # ---------------------------------------------------------------- model error (linearised GP variance)
    def linearise(self, theta: Any) -> None:
        """Fix the model-error covariance of ``model_error="gp"`` at parameters ``theta`` (T, n).

        Features ``y = mean(z) + e`` with ``e ~ N(0, diag(v))``, ``v`` the leaves' predictive variance
        (noise included) at ``theta``'s leaf latents; linearised, the points get the covariance
        ``S = A diag(v) A^T`` with ``A`` the Jacobian of the camera-space points in the features (at
        ``theta``). The likelihood of the visible coordinates becomes ``N(x_o; mu_o, S_oo + N_o)``, with
        ``N`` the noise (``sigma^2 / W`` per joint); the true points given the parameters are Gaussian with
        mean ``mu + S_{:,o} (S_oo + N_o)^-1 (x_o - mu_o)`` and covariance ``S - S_{:,o} (S_oo + N_o)^-1 S_{o,:}``.
        """
        if self.model_error == "none":
            self._lin = None
            return
        th = torch.as_tensor(np.asarray(theta, dtype=np.float64), dtype=_DT)
        T = self.num_frames
        frames = torch.arange(T)
        z, R, t, c = self.unpack(th, frames)
        P = self.num_points
        if self._me.cov is not None:  # empirical, model frame -> camera with the rotation at theta
            C = self._me.cov.reshape(P, 3, P, 3)
            C = C.expand(T, P, 3, P, 3).clone()
            unseen = self.w <= 0
            done = torch.zeros(T, dtype=torch.bool)
            if self._me.hidden is not None:  # a whole occlusion group unseen: that group's joint residual
                assert self._me.hidden_points is not None
                for f in torch.nonzero(unseen.any(1)).flatten().tolist():
                    g = torch.nonzero((self._me.hidden_points == unseen[f]).all(1)).flatten()
                    if g.numel():
                        C[f] = self._me.hidden[int(g[0])].reshape(P, 3, P, 3)
                        done[f] = True
            if self._me.occluded is not None:  # other unseen points: their hidden-part residual, uncorrelated
                for f, j in torch.nonzero(unseen & ~done[:, None]).tolist():
                    if torch.isfinite(self._me.occluded[j]).all():
                        C[f, j, :, :, :] = 0.0
                        C[f, :, :, j, :] = 0.0
                        C[f, j, :, j, :] = self._me.occluded[j]
            S = torch.einsum("tia,tpasb,tjb->tpisj", R.detach(), C, R.detach()).reshape(T, 3 * P, 3 * P)
        else:
            with torch.no_grad():
                lat = self.decoder.all_latents(z)
                _, v = self.prior.decode_latents(lat, with_var=True)
                Y0 = self.decoder.features(z)
            assert v is not None
            with torch.enable_grad():
                Yv = Y0.detach().clone().requires_grad_(True)
                cam = self._points_from_features(Yv, R.detach(), t.detach(), None if c is None else c.detach())
                flat = cam.reshape(T, 3 * P)
                A = torch.stack([torch.autograd.grad(flat[:, k].sum(), Yv, retain_graph=k < 3 * P - 1)[0]
                                 for k in range(3 * P)], 1)  # (T, 3P, D)
            S = (A * v[:, None, :]) @ A.transpose(1, 2)  # (T, 3P, 3P)
        S = 0.5 * (S + S.transpose(1, 2))
        noise = (self.sigma**2).repeat(P)  # (3P,)
        w = self.w.repeat_interleave(3, dim=1)  # (T, 3P)
        Q = torch.zeros(T, 3 * P, 3 * P, dtype=_DT)
        cond = torch.empty(T, 3 * P, 3 * P, dtype=_DT)
        for f in range(T):
            o = torch.nonzero(w[f] > 0).squeeze(1)
            Soo = S[f][o][:, o] + torch.diag(noise[o] / w[f, o])
            L = torch.linalg.cholesky(Soo)
            Qo = torch.cholesky_inverse(L)
            Q[f][o.unsqueeze(1), o.unsqueeze(0)] = Qo
            G = S[f] @ Q[f]
            cond[f] = S[f] - G @ S[f]
        cond = 0.5 * (cond + cond.transpose(1, 2))
        self._lin = {"Q": Q, "S": S, "cond": cond, "cond_sqrt": _psd_sqrt(cond)}

    def _points_from_features(self, Y, R, t, c) -> torch.Tensor:
        Rl, root = self.layout.from_features(Y)
        if c is None:
            off, soff = self.offsets, self.site_offsets
        else:
            o = self.shape_model.offsets(c, self.sk, include_end_sites=True)
            off, soff = o[..., : self.sk.num_joints, :], o[..., self.sk.num_joints:, :]
        pts = forward_kinematics(self.sk, Rl, root, offsets=off, include_end_sites=self.sites,
                                 end_site_offsets=soff if self.sites else None)
        return pts @ R.transpose(-1, -2) + t[:, None, :]

    @property
    def uses_model_error(self) -> bool:
        return self.model_error != "none" and self._lin is not None

    def true_points(self, theta: Any, frames: Any, rng: np.random.Generator | None = None) -> torch.Tensor:
        """``(M, P, 3)`` draws of the true points given parameters (model error: the conditional Gaussian;
        without: the decoded points themselves)."""
        theta = torch.as_tensor(theta, dtype=_DT)
        frames = torch.as_tensor(frames, dtype=torch.int64)
        mu = self.joints(theta, frames)
        if not self.uses_model_error:
            return mu
        assert self._lin is not None
        M, P = mu.shape[:2]
        r = ((self.y[frames] - mu) * (self.w[frames] > 0)[..., None]).reshape(M, 3 * P)
        gain = self._lin["S"][frames] @ self._lin["Q"][frames]
        mean = mu.reshape(M, 3 * P) + (gain @ r[..., None])[..., 0]
        rng = rng or np.random.default_rng(0)
        xi = torch.as_tensor(rng.standard_normal((M, 3 * P)), dtype=_DT)
        Lc = self._lin["cond_sqrt"][frames]  # (M, 3P, 3P)
        return (mean + (Lc @ xi[..., None])[..., 0]).reshape(M, P, 3)

    def log_prob(self, theta: torch.Tensor, frames: torch.Tensor) -> torch.Tensor:
        """Unnormalised log posterior ``(M,)`` of parameters ``theta`` (M, n) of frames ``frames`` (M,)."""
        z, R, t, c = self.unpack(theta, frames)
        cam = self._points(z, R, t, c)
        w = self.w[frames]
        if self.uses_model_error:
            assert self._lin is not None
            M, P = cam.shape[:2]
            r = ((cam - self.y[frames]) * (w > 0)[..., None]).reshape(M, 3 * P)
            keys, counts = torch.unique_consecutive(frames, return_counts=True)
            Q = self._lin["Q"]
            quad = torch.cat([((rb @ Q[k]) * rb).sum(-1)
                              for k, rb in zip(keys.tolist(), torch.split(r, counts.tolist()), strict=True)])
            lp = -0.5 * quad + self._tree_log_prior(z, frames)
        else:
            r = (cam - self.y[frames]) / self.sigma
            s = (r * r).sum(-1)
            if self.noise == "gaussian":
                ll = -0.5 * s
            else:
                ll = -0.5 * (self.df + 3) * torch.log1p(s / self.df)
            lp = (w * (ll + self._const)).sum(-1) + self._tree_log_prior(z, frames)
        if self.nshape:
            lp = lp + self.shape_model.log_prior(c)
        if self.rotation_mode == "full":  # Haar measure in exponential coordinates
            a = theta[:, self.nlat:self.nlat + 3].norm(dim=-1)
            a2 = (a * a).clamp_min(1e-300)
            jac = torch.where(a < 1e-4, 1 - a * a / 12, 2 * (1 - torch.cos(a)) / a2)
            lp = lp + torch.log(jac.clamp_min(1e-300)) + torch.where(a < math.pi, 0.0, -math.inf)
        return lp


class LatentPosterior(BatchedPosterior):
    """The posterior of latents given new feature rows (see the module docstring).

    Parameters
    ----------
    model
        A trained :class:`hgplvm.HGPLVM` (or an :class:`estimators.dog.DogModel` holding one).
    Y : (T, D)
        New rows in Y's units; unobserved entries may be NaN.
    mask : (T, D) or (D,) bool, optional
        True where observed (default: every finite entry).
    free : {"all", "root"}
        Every node's latent (the tree as the prior), or the root's with every other node decoded.
    root
        The root to sample under (models with several roots).
    """

    def __init__(self, model: HGPLVM | DogModel, Y: Any, mask: Any = None, *, free: str = "all", root: str | None = None) -> None:
        from hgplvm import HGPLVM

        prior = getattr(model, "prior", model)
        if not isinstance(prior, HGPLVM):
            raise ValueError(f"the latent posterior needs an hgplvm.HGPLVM, got {type(prior).__name__}")
        if free not in ("all", "root"):
            raise ValueError(f"free must be 'all' or 'root', got {free!r}")
        self.prior, self.free = prior, free
        Yt = np.asarray(Y, dtype=np.float64)
        if Yt.ndim == 1:
            Yt = Yt[None]
        D = prior.num_columns
        if Yt.ndim != 2 or Yt.shape[1] != D:
            raise ValueError(f"Y must be (T, {D}), got shape {Yt.shape}")
        if mask is None:
            m = np.isfinite(Yt)
        else:
            m = np.asarray(mask)
            if m.dtype != bool:
                raise ValueError(f"mask must be boolean (True = observed), got dtype {m.dtype}")
            if m.shape not in ((D,), Yt.shape):
                raise ValueError(f"mask must have shape ({D},) or {Yt.shape}")
            m = np.broadcast_to(m, Yt.shape).copy()
        bad = m & ~np.isfinite(Yt)
        if bad.any():
            r, c = np.argwhere(bad)[0]
            raise ValueError(f"Y has a non-finite observed value at row {r}, column {c} (mask it out)")
        if not m.any(1).all():
            raise ValueError(f"row {int(np.flatnonzero(~m.any(1))[0])} of Y has no observed column")
        self.root = prior.resolve_root(root)
        self.num_frames = Yt.shape[0]
        self.mask = torch.as_tensor(m)
        Yn = (torch.as_tensor(np.nan_to_num(Yt), dtype=_DT) - prior.Y_mean) / prior.Y_scale
        self.Yn = torch.where(self.mask, Yn, torch.zeros_like(Yn))
        self.nodes = [self.root] if free == "root" else prior.nodes_below(self.root)
        self.dims = {n: prior.node(n).latent_dim for n in self.nodes}
        self.names = tuple(f"{n}[{k}]" for n, q in self.dims.items() for k in range(q))

    def unpack(self, theta: torch.Tensor) -> dict[str, torch.Tensor]:
        z, s = {}, 0
        for n, q in self.dims.items():
            z[n] = theta[:, s:s + q]
            s += q
        if self.free == "root":
            z = self.prior.decode(z[self.root], root=self.root, with_var=False).latents
        return z

    def log_prob(self, theta: torch.Tensor, frames: torch.Tensor) -> torch.Tensor:
        """Unnormalised log posterior ``(M,)`` of latents ``theta`` (M, n) of rows ``frames`` (M,)."""
        prior = self.prior
        z = self.unpack(theta)
        if self.free == "root":
            xr = z[self.root]
            lp = torch.zeros(xr.shape[:-1], dtype=xr.dtype)
            if prior.spec.root_prior != "none":
                lp = lp - 0.5 * (xr * xr).sum(-1) - 0.5 * xr.shape[-1] * math.log(2 * math.pi)
        else:
            lp = prior.latent_log_prior(z, root=self.root)
        posts = prior.posteriors()
        Yn, m = self.Yn[frames], self.mask[frames]
        for leaf in prior.spec.leaves:
            if leaf not in z:
                continue
            cols = prior.leaf_columns(leaf)
            lp = lp + prior.node(leaf).predictive_log_density(posts[leaf], z[leaf], Yn[:, cols], m[:, cols])
        return lp

    def features(self, theta: Any) -> tuple[torch.Tensor, torch.Tensor]:
        """Decoded mean and predictive variance ``(M, D)`` (Y units) of latents ``theta`` (M, n)."""
        with torch.no_grad():
            mean, var = self.prior.decode_latents(self.unpack(torch.as_tensor(theta, dtype=_DT)))
        assert var is not None
        return mean, var

