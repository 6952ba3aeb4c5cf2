/* log of advanced.expected_rescaled_range(n) (Anis-Lloyd-Peters):
 * log(((n - 1/2)/n) Γ((n-1)/2) / (sqrt(π) Γ(n/2)) Σ_{i=1}^{n-1} sqrt((n-i)/i)); w holds n
 * doubles. Used for window sizes beyond the baked tables (C's lgamma, not CPython's). */
static double sv_log_expected_rs(int size, double *w)
{
    const double gamma_ratio =
        exp(lgamma((double)(size - 1) / 2.0) - lgamma((double)size / 2.0)) / 1.7724538509055159;
    for (int i = 1; i < size; i++) {
        w[i - 1] = sqrt((double)(size - i) / (double)i);
    }
    return log(((double)size - 0.5) / (double)size * gamma_ratio * sv_np_sum(w, size - 1));
}
