/* np.var(x, ddof=ddof): μ = sum(x)/n, then sum((x - μ)²) / (n - ddof); w holds n doubles. */
static double sv_np_var(const double *x, int n, int ddof, double *w)
{
    const double mean = sv_np_sum(x, n) / (double)n;
    for (int i = 0; i < n; i++) {
        const double d = x[i] - mean;
        w[i] = d * d;
    }
    return sv_np_sum(w, n) / (double)(n - ddof);
}
