/* Orthonormal basis (one row per degree) of the polynomials of degree < terms on
 * np.linspace(-1, 1, size), for size > terms: q_0 = 1/sqrt(size), q_c = t q_{c-1}
 * orthogonalised twice against q_0..q_{c-1} and normalised (Stieltjes). It spans what
 * numpy.linalg.qr(np.vander(t, terms, increasing=True)) spans: the DFA residuals agree with
 * Python's to rounding. Used for window sizes beyond the baked tables. */
static void sv_polynomial_basis(int size, int terms, double *basis)
{
    const double step = 2.0 / (double)(size - 1);
    for (int k = 0; k < size; k++) {
        basis[k] = 1.0 / sqrt((double)size);
    }
    for (int c = 1; c < terms; c++) {
        double *v = basis + (size_t)c * (size_t)size;
        const double *previous = v - size;
        double norm = 0.0;
        for (int k = 0; k < size; k++) {
            const double t = k == size - 1 ? 1.0 : (double)k * step + -1.0;
            v[k] = t * previous[k];
        }
        sv_remove_projections(v, basis, c, size);
        sv_remove_projections(v, basis, c, size);
        for (int k = 0; k < size; k++) {
            norm += v[k] * v[k];
        }
        norm = sqrt(norm);
        for (int k = 0; k < size; k++) {
            v[k] /= norm;
        }
    }
}
