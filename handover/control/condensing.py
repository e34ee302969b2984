"""The condensing of the RTI's multiple-shooting linearization (`OcpEvaluator.
condense`, `condensed_residuals`, `condensed_rows`): the states eliminated,
x_k = x̄_k + g_k + G_k ΔU, and the residuals and constraint rows through
them, as compiled loops that skip the zeros of the Jacobians and of G.

G may carry leading columns before the inputs' (`OcpEvaluator.n_theta`:
the sensitivities to θ = (x0, u_h) of the RTI's preparation,
`RtiSolver.prepare`); every product carries them too."""

from handover.jit import kernel
from handover.robot.rotors import rate_scale_log_slope


@kernel
def condense_into(A, B, d, g, G, lead, B_h):
    """The recursion of `OcpEvaluator.condense` from the shooting map's
    Jacobians A (N, nx, nx), B (N, nx, n) and defects d (N, nx), into g and G
    (zero on entry but for Θ_0 in its `lead` columns): g_k+1 = A_k g_k + d_k,
    G_k+1 = A_k G_k + [Θ-part .. B_k ..]; with lead = nx + 4 the last 4 of
    the leading columns (u_h) also get B_h = ∂F/∂u_h (nx, 4) at each step. G_k
    has nonzero columns only before lead + k·n (the inputs before node k),
    and the zeros of A_k (the person's block of (10) is the identity,
    uncoupled from the robot's) are skipped."""
    N, nx, n = B.shape
    for k in range(N):
        cols = lead + k * n
        for i in range(nx):
            s = d[k, i]
            for m in range(nx):
                a = A[k, i, m]
                if a != 0.0:
                    s += a * g[k, m]
                    for j in range(cols):
                        G[k + 1, i, j] += a * G[k, m, j]
            g[k + 1, i] = s
            for j in range(n):
                G[k + 1, i, cols + j] = B[k, i, j]
            if lead > 0:
                for j in range(4):
                    G[k + 1, i, lead - 4 + j] += B_h[i, j]


@kernel
def linearized_row_into(value, jacobian, g, G, cols, row):
    """One row f + ∂f/∂x (g + G ΔU) through the condensed state: returns
    f + ∂f/∂x g and writes ∂f/∂x G into row (nz,), skipping the zeros of
    ∂f/∂x (nx,) and G's columns from `cols` on, which are zero."""
    row[:] = 0.0
    for m in range(jacobian.shape[0]):
        a = jacobian[m]
        if a != 0.0:
            value += a * g[m]
            Gm = G[m]
            for j in range(cols):
                row[j] += a * Gm[j]
    return value


@kernel
def condensed_rows_into(c, J_c, G, g, X, U, i_gamma, rotor_limits, motor, value, A):
    """`OcpEvaluator.condensed_rows` from the state constraints c (N+1, NC)
    and ∂c/∂x (N+1, NC, nx) at every node and the condensed states (G, g):
    block k holds c(x_k+1) + ∂c/∂x (g_k+1 + G_k+1 ΔU), γ_k+1 (the rows of
    G_k+1), and the rotor-rate rows r_k = u_k / s(γ_k) (`rotor_rate_rows`)
    through γ_k. The products skip the zeros of ∂c/∂x (most of it: each row
    depends on a few states) and the columns of G_k+1 past (k+1)·n (inputs
    after node k), which are zero."""
    N, n = U.shape
    nc = J_c.shape[1]
    nz = G.shape[2]
    lead = nz - N * n  # the leading parameter columns (`OcpEvaluator.condense`)
    for k in range(N):
        node = k + 1
        cols = lead + node * n
        for i in range(nc):
            value[k, i] = linearized_row_into(c[node, i], J_c[node, i], g[node], G[node],
                                               cols, A[k, i])
        for i in range(n):
            value[k, nc + i] = X[node, i_gamma + i] + g[node, i_gamma + i]
            A[k, nc + i, :] = G[node, i_gamma + i, :]
            # (23f) at node k: r = u / s(γ), ∂r/∂u = 1/s, ∂r/∂γ = −r d(ln s)/dγ.
            s, dlns = rate_scale_log_slope(X[k, i_gamma + i], rotor_limits[0, i],
                                           rotor_limits[1, i], motor)
            r = U[k, i] / s
            dr_dg = -r * dlns
            value[k, nc + n + i] = r + dr_dg * g[k, i_gamma + i]
            row = A[k, nc + n + i]
            Gg = G[k, i_gamma + i]
            for j in range(nz):
                row[j] = dr_dg * Gg[j]
            row[lead + k * n + i] += 1.0 / s


@kernel
def condensed_residuals_into(J_y, r_y, G, g, n, M, r0):
    """`OcpEvaluator.condensed_residuals`: M_k = J_y,k G_k and r0_k = r_y,k +
    J_y,k g_k per node, skipping the zeros of J_y (~90 % of it: each output
    depends on a few states) and G_k's columns past k·n, which are zero."""
    K, ny = J_y.shape[:2]
    nz = G.shape[2]
    lead = nz - (K - 1) * n  # the leading parameter columns (`OcpEvaluator.condense`)
    for k in range(K):
        cols = min(lead + k * n, nz)
        for i in range(ny):
            r0[k, i] = linearized_row_into(r_y[k, i], J_y[k, i], g[k], G[k], cols, M[k, i])
