/* _common.fit_slope: least-squares slope of ys on xs; NaN for < 2 points or sxx = 0. */
static double sv_fit_slope(const double *xs, const double *ys, int count)
{
    double mean_x = 0.0, mean_y = 0.0, sxx = 0.0, sxy = 0.0;
    if (count < 2) {
        return NAN;
    }
    for (int i = 0; i < count; i++) {
        mean_x += xs[i];
        mean_y += ys[i];
    }
    mean_x /= (double)count;
    mean_y /= (double)count;
    for (int i = 0; i < count; i++) {
        sxx += (xs[i] - mean_x) * (xs[i] - mean_x);
        sxy += (xs[i] - mean_x) * (ys[i] - mean_y);
    }
    if (sxx == 0.0) {
        return NAN;
    }
    return sxy / sxx;
}
