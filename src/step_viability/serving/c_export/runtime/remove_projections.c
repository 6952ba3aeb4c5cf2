/* v -= (q_b . v) q_b for the rows q_0 .. q_{count-1} of basis (size doubles each), in turn. */
static void sv_remove_projections(double *v, const double *basis, int count, int size)
{
    for (int b = 0; b < count; b++) {
        const double *q = basis + (size_t)b * (size_t)size;
        double dot = 0.0;
        for (int k = 0; k < size; k++) {
            dot += q[k] * v[k];
        }
        for (int k = 0; k < size; k++) {
            v[k] -= dot * q[k];
        }
    }
}
