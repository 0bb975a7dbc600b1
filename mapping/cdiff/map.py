"""`CertifiedMap`: evaluation, inverse and serialisation of a fitted certified map."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from typing import Any, ClassVar

import numpy as np

from mapping import _kernels, quat, validate
from mapping.base import FitReport, Map
from mapping.cdiff.certificate import Certificate
from mapping.cdiff.reference import orientation_numpy, position_numpy
from mapping.cdiff.swirls import SWIRL_COLUMNS, as_swirls, swirl_gradient_bound
from mapping.errors import MappingError


class CertifiedMap(Map):
    """`Phi = S_n o ... o S_1 o (M p + b)` with a `Certificate` in `report.certificate`."""

    kind: ClassVar[str] = "cdiff"

    def __init__(
        self,
        *,
        method: str,
        src: np.ndarray,
        dst: np.ndarray,
        report: FitReport,
        M: np.ndarray,
        b: np.ndarray,
        C: np.ndarray,
        W: np.ndarray,
        sigma: np.ndarray,
        orientation: Mapping[str, Any] | None,
        swirls: np.ndarray | None = None,
    ) -> None:
        super().__init__(method=method, src=src, dst=dst, report=report)
        self.Sw = as_swirls(np.zeros((0, SWIRL_COLUMNS)) if swirls is None else swirls)
        self.M = np.ascontiguousarray(M, dtype=float).reshape(3, 3)
        self.b = np.ascontiguousarray(b, dtype=float).reshape(3)
        self.sigma = np.ascontiguousarray(sigma, dtype=float).reshape(-1)
        S = self.sigma.shape[0]
        K = self.src.shape[0]
        self.C = np.ascontiguousarray(C, dtype=float).reshape(S, K if S else 0, 3)
        self.W = np.ascontiguousarray(W, dtype=float).reshape(S, K if S else 0, 3)
        self.c2 = 0.5 / self.sigma**2 if S else np.zeros(0)
        self.Minv = np.linalg.inv(self.M)
        self._ori = None
        if orientation is not None:
            self._ori = (
                np.ascontiguousarray(orientation["centres"], dtype=float).reshape(-1, 3),
                np.ascontiguousarray(orientation["rotvecs"], dtype=float).reshape(-1, 3),
                0.5 / float(orientation["sigma_m"]) ** 2,
                np.ascontiguousarray(orientation["q0"], dtype=float).reshape(4),
                float(orientation["sigma_m"]),
            )
        for a in (self.M, self.b, self.Sw, self.C, self.W, self.c2, self.Minv):
            a.setflags(write=False)

    @property
    def certificate(self) -> Certificate:
        return self.report.certificate

    @property
    def n_steps(self) -> int:
        return int(self.sigma.shape[0])

    @property
    def maps_orientation(self) -> bool:
        return self._ori is not None

    # -- evaluation -----------------------------------------------------------------------
    def _eval(self, P: np.ndarray, want_jac: bool) -> tuple[np.ndarray, np.ndarray]:
        if not _kernels.enabled():
            return position_numpy(P, self.M, self.b, self.Sw, self.C, self.W, self.c2)
        P = np.ascontiguousarray(P, dtype=float)
        Y = np.empty_like(P)
        J = np.empty((P.shape[0] if want_jac else 0, 3, 3))
        _kernels.cdiff().eval_points(
            P, self.M, self.b, self.Sw, self.C, self.W, self.c2, want_jac, Y, J
        )
        return Y, J

    def _position(self, P: np.ndarray) -> np.ndarray:
        return self._eval(P, False)[0]

    def _jacobian(self, P: np.ndarray) -> np.ndarray:
        return self._eval(P, True)[1]

    def _orientation(self, P: np.ndarray, Q: np.ndarray) -> np.ndarray:
        if self._ori is None:
            return Q
        cen, om, c2, q0, _ = self._ori
        if not _kernels.enabled():
            return orientation_numpy(P, Q, cen, om, c2, q0)
        out = np.empty((P.shape[0], 4))
        _kernels.cdiff().eval_orientation(
            np.ascontiguousarray(P, dtype=float),
            np.ascontiguousarray(Q, dtype=float),
            cen,
            om,
            c2,
            q0,
            out,
        )
        return out

    def _pose1(self, p: np.ndarray, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        P = p[None, :]
        return self._position(P)[0], self._orientation(P, q[None, :])[0]

    def pose(self, p: Any, wxyz: Any) -> tuple[np.ndarray, np.ndarray]:
        """Mapped position and orientation (w >= 0) of one pose in one compiled call (the
        control loop's hot path), or of many (as `Map.pose`)."""
        if (
            type(p) is np.ndarray
            and type(wxyz) is np.ndarray
            and p.shape == (3,)
            and wxyz.shape == (4,)
            and p.dtype == np.float64
            and wxyz.dtype == np.float64
            and _kernels.enabled()
        ):
            out = np.empty(7)
            args = self._pose_args
            if self.__dict__["_pose_kernel"](p, wxyz, *args, out):
                return out[:3], out[3:]
        return super().pose(p, wxyz)

    @property
    def _pose_args(self) -> tuple[Any, ...]:
        args = self.__dict__.get("_pose_args_cache")
        if args is None:
            if self._ori is None:
                cen, om, c2, q0 = np.zeros((0, 3)), np.zeros((0, 3)), 1.0, np.array([1.0, 0, 0, 0])
            else:
                cen, om, c2, q0, _ = self._ori
            args = (
                self.M,
                self.b,
                self.Sw,
                self.C,
                self.W,
                self.c2,
                cen,
                om,
                c2,
                q0,
                self._ori is not None,
            )
            self.__dict__["_pose_args_cache"] = args
            self.__dict__["_pose_kernel"] = _kernels.cdiff().pose_one
        return args

    def reference(self, P: np.ndarray, Q: np.ndarray | None = None) -> tuple[np.ndarray, ...]:
        """The numpy reference: (positions (N, 3), Jacobians (N, 3, 3)[, orientations (N, 4)])."""
        P = np.asarray(P, dtype=float).reshape(-1, 3)
        Y, J = position_numpy(P, self.M, self.b, self.Sw, self.C, self.W, self.c2)
        if Q is None:
            return Y, J
        Q = quat.normalize(np.asarray(Q, dtype=float).reshape(-1, 4))
        if self._ori is None:
            return Y, J, Q
        cen, om, c2, q0, _ = self._ori
        return Y, J, orientation_numpy(P, Q, cen, om, c2, q0)

    def inverse_position(
        self, p_hat: Any, *, p0: Any = None, max_iterations: int = 100
    ) -> np.ndarray:
        """The primary position(s) mapped to `p_hat`, step by step in reverse order.

        Every step is a contraction-perturbed identity (the certificate), so each step's
        preimage is unique and found by Newton with a fixed-point fallback; the whole map is
        onto R^3, so every `p_hat` has exactly one preimage. `p0` is accepted for interface
        compatibility and ignored.
        """
        Y, single = validate.as_points("p_hat", p_hat)
        validate.count("max_iterations", max_iterations, minimum=1)
        X = np.empty_like(Y)
        tol = 1e-13
        kern = _kernels.cdiff() if _kernels.enabled() else _kernels.python(_kernels.cdiff())
        failed = kern.invert_points(
            np.ascontiguousarray(Y),
            self.Minv,
            self.b,
            self.Sw,
            self.C,
            self.W,
            self.c2,
            tol,
            int(max_iterations),
            X,
        )
        res = np.linalg.norm(self._position(X) - Y, axis=1)
        if failed or not (res <= self.inverse_tol_m).all():
            # polish with the generic damped Newton (quadratic near the solution)
            return super().inverse_position(Y[0] if single else Y, p0=X[0] if single else X)
        return X[0] if single else X

    # -- serialisation --------------------------------------------------------------------
    def _params(self) -> dict[str, Any]:
        ori = None
        if self._ori is not None:
            cen, om, _, q0, sig = self._ori
            ori = {
                "centres": cen.tolist(),
                "rotvecs": om.tolist(),
                "sigma_m": sig,
                "q0": q0.tolist(),
            }
        return {
            "M": self.M.tolist(),
            "b": self.b.tolist(),
            "centres": self.C.tolist(),
            "weights": self.W.tolist(),
            "sigma_m": self.sigma.tolist(),
            "swirls": self.Sw.tolist(),
            "orientation": ori,
            "certificate": self.certificate.to_dict(),
        }

    @classmethod
    def _from_params(cls, params: Mapping[str, Any], **envelope: Any) -> CertifiedMap:
        try:
            cert = Certificate.from_dict(params["certificate"])
            report = dataclasses.replace(envelope.pop("report"), certificate=cert)
            m = cls(
                report=report,
                M=np.asarray(params["M"], dtype=float),
                b=np.asarray(params["b"], dtype=float),
                C=np.asarray(params["centres"], dtype=float),
                W=np.asarray(params["weights"], dtype=float),
                sigma=np.asarray(params["sigma_m"], dtype=float),
                orientation=params.get("orientation"),
                swirls=as_swirls(params.get("swirls", [])),
                **envelope,
            )
        except (KeyError, TypeError, ValueError, np.linalg.LinAlgError) as exc:
            raise MappingError(f"d: malformed cdiff parameters ({exc})") from None
        if not cert.valid or not (
            np.isfinite(m.M).all()
            and np.isfinite(m.W).all()
            and (m.sigma > 0).all()
            and np.isfinite(m.Sw).all()
            and len(cert.swirl_gradient_bounds) == m.Sw.shape[0]
            and len(cert.step_lipschitz) == m.n_steps
            # the swirls' bounds are closed forms of their parameters: they must agree
            and all(
                math.isclose(b, swirl_gradient_bound(sw), rel_tol=1e-9)
                for b, sw in zip(cert.swirl_gradient_bounds, m.Sw, strict=True)
            )
        ):
            raise MappingError("d: the cdiff certificate or parameters are invalid")
        return m
