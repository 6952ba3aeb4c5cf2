/* advanced._all_equal: whether x[1..n) all equal x[0] (a window of equal samples, whose
 * deviations from a floating-point mean need not be 0). */
static int sv_all_equal(const double *x, int n)
{
    for (int i = 1; i < n; i++) {
        if (x[i] != x[0]) {
            return 0;
        }
    }
    return 1;
}
