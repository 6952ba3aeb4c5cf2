/* numpy's float64 add.reduce over a contiguous row: pairwise summation (blocks of < 8 summed in
 * turn, blocks of <= 128 with 8 accumulators, longer ones split in two at a multiple of 8),
 * starting from the identity 0.0. */
static double sv_pairwise(const double *a, int n)
{
    if (n < 8) {
        double res = 0.0;
        for (int i = 0; i < n; i++) {
            res += a[i];
        }
        return res;
    }
    if (n <= 128) {
        double r[8];
        double res;
        int i;
        for (int j = 0; j < 8; j++) {
            r[j] = a[j];
        }
        for (i = 8; i < n - (n % 8); i += 8) {
            for (int j = 0; j < 8; j++) {
                r[j] += a[i + j];
            }
        }
        res = ((r[0] + r[1]) + (r[2] + r[3])) + ((r[4] + r[5]) + (r[6] + r[7]));
        for (; i < n; i++) {
            res += a[i];
        }
        return res;
    } else {
        int half = n / 2;
        half -= half % 8;
        return sv_pairwise(a, half) + sv_pairwise(a + half, n - half);
    }
}

static double sv_np_sum(const double *a, int n)
{
    return 0.0 + sv_pairwise(a, n);
}
