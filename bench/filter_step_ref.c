/* The reference MEKF step in C (-O2), for bench/filter_step.py only (not part of the package).
 *
 * The same equations as gse/estimation/mekf.py and gse/estimation/kernel.py: propagation with the held rate (rotation quaternion with the
 * small-angle series, Θ = A(δq), Ψ = −Δt/2 (Θ + I), trapezoidal noise, block form), update with the full-angle
 * innovation, 3×3 cofactor inverse, NIS gate, Joseph form and multiplicative reset. Row-major double arrays:
 * q[4], b[3], P[36] (6×6), qdiag[6], qm[4], R[9].
 */
#include <math.h>

static void rotq(double d0, double d1, double d2, double r[4]) {
    double ang = sqrt(d0 * d0 + d1 * d1 + d2 * d2), half = 0.5 * ang, k;
    if (ang < 1e-6) k = 0.5 - ang * ang / 48.0; else k = sin(half) / ang;
    r[0] = k * d0; r[1] = k * d1; r[2] = k * d2; r[3] = cos(half);
}

static void qmul_norm(const double r[4], double q[4]) {
    double p1 = r[0], p2 = r[1], p3 = r[2], p4 = r[3], q1 = q[0], q2 = q[1], q3 = q[2], q4 = q[3];
    double x = p4 * q1 + q4 * p1 - (p2 * q3 - p3 * q2);
    double y = p4 * q2 + q4 * p2 - (p3 * q1 - p1 * q3);
    double z = p4 * q3 + q4 * p3 - (p1 * q2 - p2 * q1);
    double w = p4 * q4 - (p1 * q1 + p2 * q2 + p3 * q3);
    double n = sqrt(x * x + y * y + z * z + w * w);
    q[0] = x / n; q[1] = y / n; q[2] = z / n; q[3] = w / n;
}

static void step(double *q, double *b, double *P, const double *u, double h, const double *qd) {
    double r[4], th[3][3], A[3][3], B[3][3], D[3][3], U[3][3], V[3][3], X[3][3], Y[3][3], T[3][3], hq[6];
    int i, j;
    rotq((u[0] - b[0]) * h, (u[1] - b[1]) * h, (u[2] - b[2]) * h, r);
    qmul_norm(r, q);
    {
        double q1 = r[0], q2 = r[1], q3 = r[2], q4 = r[3], d = q4 * q4 - q1 * q1 - q2 * q2 - q3 * q3;
        th[0][0] = d + 2 * q1 * q1; th[1][1] = d + 2 * q2 * q2; th[2][2] = d + 2 * q3 * q3;
        th[0][1] = 2 * (q1 * q2 + q4 * q3); th[1][0] = 2 * (q1 * q2 - q4 * q3);
        th[0][2] = 2 * (q1 * q3 - q4 * q2); th[2][0] = 2 * (q1 * q3 + q4 * q2);
        th[1][2] = 2 * (q2 * q3 + q4 * q1); th[2][1] = 2 * (q2 * q3 - q4 * q1);
    }
    double c = -0.5 * h;
    for (i = 0; i < 6; i++) hq[i] = 0.5 * h * qd[i];
    for (i = 0; i < 3; i++)
        for (j = 0; j < 3; j++) { A[i][j] = P[i * 6 + j]; B[i][j] = P[i * 6 + 3 + j]; D[i][j] = P[(3 + i) * 6 + 3 + j]; }
    for (i = 0; i < 3; i++) { A[i][i] += hq[i]; D[i][i] += hq[3 + i]; }
    for (i = 0; i < 3; i++)
        for (j = 0; j < 3; j++) { U[i][j] = A[i][j] + c * B[j][i]; V[i][j] = B[i][j] + c * D[i][j]; }
    for (i = 0; i < 3; i++)
        for (j = 0; j < 3; j++) {
            double su = th[i][0] * U[0][j] + th[i][1] * U[1][j] + th[i][2] * U[2][j];
            double sv = th[i][0] * V[0][j] + th[i][1] * V[1][j] + th[i][2] * V[2][j];
            Y[i][j] = sv + c * D[i][j];
            X[i][j] = su + c * B[j][i];
        }
    for (i = 0; i < 3; i++)
        for (j = 0; j < 3; j++) X[i][j] += c * Y[i][j];
    for (i = 0; i < 3; i++)
        for (j = 0; j < 3; j++) T[i][j] = X[i][0] * th[j][0] + X[i][1] * th[j][1] + X[i][2] * th[j][2] + c * Y[i][j];
    for (i = 0; i < 3; i++) { T[i][i] += hq[i]; D[i][i] += hq[3 + i]; }
    for (i = 0; i < 3; i++)
        for (j = 0; j < 3; j++) {
            P[i * 6 + j] = 0.5 * (T[i][j] + T[j][i]);
            P[(3 + i) * 6 + 3 + j] = 0.5 * (D[i][j] + D[j][i]);
            P[i * 6 + 3 + j] = Y[i][j];
            P[(3 + j) * 6 + i] = Y[i][j];
        }
}

void propagate_n(double *q, double *b, double *P, const double *u, double h, const double *qd, long n) {
    for (long k = 0; k < n; k++) step(q, b, P, u, h, qd);
}

/* returns 0 not attempted, 1 applied, 2 rejected; *nis_out the NIS */
int update(double *q, double *b, double *P, const double *qm, const double *R, double gate, double *nis_out) {
    double dot = qm[0] * q[0] + qm[1] * q[1] + qm[2] * q[2] + qm[3] * q[3], s = dot < 0.0 ? -1.0 : 1.0;
    double q1 = q[0], q2 = q[1], q3 = q[2], q4 = q[3], m1 = qm[0], m2 = qm[1], m3 = qm[2], m4 = qm[3];
    double z[3], S[9], Si[9], K[6][3], dx[6], M[6][6], KR[6][3], Pn[6][6], r[4];
    int i, j;
    z[0] = 2.0 * s * (q4 * m1 - m4 * q1 - (q2 * m3 - q3 * m2));
    z[1] = 2.0 * s * (q4 * m2 - m4 * q2 - (q3 * m1 - q1 * m3));
    z[2] = 2.0 * s * (q4 * m3 - m4 * q3 - (q1 * m2 - q2 * m1));
    for (i = 0; i < 3; i++)
        for (j = 0; j < 3; j++) S[i * 3 + j] = P[i * 6 + j] + R[i * 3 + j];
    double a = S[0], bb = S[1], cc = S[2], d = S[3], e = S[4], f = S[5], g = S[6], hh = S[7], ii = S[8];
    Si[0] = e * ii - f * hh; Si[1] = cc * hh - bb * ii; Si[2] = bb * f - cc * e;
    Si[3] = f * g - d * ii; Si[4] = a * ii - cc * g; Si[5] = cc * d - a * f;
    Si[6] = d * hh - e * g; Si[7] = bb * g - a * hh; Si[8] = a * e - bb * d;
    double det = a * Si[0] + bb * Si[3] + cc * Si[6];
    for (i = 0; i < 9; i++) Si[i] /= det;
    double nis = 0.0;
    for (i = 0; i < 3; i++)
        for (j = 0; j < 3; j++) nis += z[i] * Si[i * 3 + j] * z[j];
    *nis_out = nis;
    if (!isfinite(nis)) return 0;
    if (!(nis <= gate)) return 2;
    for (i = 0; i < 6; i++)
        for (j = 0; j < 3; j++) K[i][j] = P[i * 6] * Si[j] + P[i * 6 + 1] * Si[3 + j] + P[i * 6 + 2] * Si[6 + j];
    for (i = 0; i < 6; i++) dx[i] = K[i][0] * z[0] + K[i][1] * z[1] + K[i][2] * z[2];
    for (i = 0; i < 6; i++)
        for (j = 0; j < 6; j++) M[i][j] = P[i * 6 + j] - (K[i][0] * P[j] + K[i][1] * P[6 + j] + K[i][2] * P[12 + j]);
    for (i = 0; i < 6; i++)
        for (j = 0; j < 3; j++) KR[i][j] = K[i][0] * R[j] + K[i][1] * R[3 + j] + K[i][2] * R[6 + j];
    for (i = 0; i < 6; i++)
        for (j = 0; j < 6; j++)
            Pn[i][j] = (M[i][j] - (M[i][0] * K[j][0] + M[i][1] * K[j][1] + M[i][2] * K[j][2])
                        + (KR[i][0] * K[j][0] + KR[i][1] * K[j][1] + KR[i][2] * K[j][2]));
    for (i = 0; i < 6; i++)
        for (j = 0; j < 6; j++) P[i * 6 + j] = 0.5 * (Pn[i][j] + Pn[j][i]);
    rotq(dx[0], dx[1], dx[2], r);
    qmul_norm(r, q);
    b[0] += dx[3]; b[1] += dx[4]; b[2] += dx[5];
    return 1;
}

/* n updates with the same measurement (the state moves towards it; every one applied unless gated) */
long update_n(double *q, double *b, double *P, const double *qm, const double *R, double gate, long n) {
    long applied = 0;
    double nis;
    for (long k = 0; k < n; k++) applied += update(q, b, P, qm, R, gate, &nis) == 1;
    return applied;
}
