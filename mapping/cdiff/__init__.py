"""The certified map "cdiff": exact at the keypoints, a proven orientation-preserving
diffeomorphism of all of R^3, with a low gradient. See `mapping/README.md`, "cdiff".

    Phi = S_n o ... o S_1 o T_m o ... o T_1 o A,   A p = M p + b (det M > 0)
    T_k(y) = o + R(theta_k(y), w) (y - o)   (a swirl, theta_k a function of rho and z only)
    S_j(y) = y + d_j(y),   d_j(y) = sum_i W_ji exp(-|y - C_ji|^2 / (2 sigma_j^2))

A swirl turns every circle about its axis w rigidly by an angle that depends only on the
circle (rho from the axis, z along it): det DT = 1, the inverse is the opposite swirl, and
||DT|| <= its closed-form `swirl_gradient_bound`. The swirls undo swapped or crossing keypoint
pairs before the steps (`_uncrossing_swirls`).

Each `d_j` interpolates (a fraction t_j of) the residuals of the keypoints where they stand
after the previous steps, and its Lipschitz constant over all of R^3 is bounded from above by
a branch and bound (`mapping._kernels_cdiff.lipschitz_bound`) to L_j < 1. Then S_j is a
diffeomorphism (injective since |d(x) - d(y)| <= L_j |x - y| < |x - y|, onto by Banach's
fixed point theorem, det(I + Dd) >= (1 - L_j)^3 > 0), and so is Phi, with

    ||DPhi|| <= ||M|| prod ||DT_k|| prod(1 + L_j),   det DPhi >= det M prod (1 - L_j)^3 > 0.

The keypoints move along straight lines to their goals (the residual of every keypoint shrinks
by the same factor 1 - t_j per step), so the fit ends with an exact step (t = 1) in a few steps.

Orientations (when given): `Psi(p, q) = exp(omega(p)) (x) q0 (x) q`, where q0 is the mean of
the keypoint rotations `dst_q (x) conj(src_q)` and `omega` is a Gaussian RBF interpolant of the
rotation vectors that remain, so Psi is exact at the keypoints and smooth in p.

Modules: `certificate`, `swirls` (geometry and choice of the swirls), `reference` (numpy
evaluation), `map` (`CertifiedMap`), `search` (candidates, steps, ranking), `fit`
(`fit_cdiff`), `warmup`. `mapping.certified` re-exports the public names.
"""
