static void sv_min_max(const double *x, int n, double *lowest, double *highest)
{
    double lo = x[0], hi = x[0];
    for (int i = 1; i < n; i++) {
        if (x[i] < lo) {
            lo = x[i];
        }
        if (x[i] > hi) {
            hi = x[i];
        }
    }
    *lowest = lo;
    *highest = hi;
}
