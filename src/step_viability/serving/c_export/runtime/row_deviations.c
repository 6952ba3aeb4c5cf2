/* _common.row_deviations: out = (x_i - x_1) - mean(x - x_1). */
static void sv_row_deviations(const double *x, int n, double *out)
{
    const double first = x[0];
    double total = 0.0;
    double mean;
    for (int i = 0; i < n; i++) {
        total += x[i] - first;
    }
    mean = total / (double)n;
    for (int i = 0; i < n; i++) {
        out[i] = (x[i] - first) - mean;
    }
}
