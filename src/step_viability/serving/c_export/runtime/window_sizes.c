/* LogSpacedWindows.sizes(n): n_0 = min, then the distinct floor(min * factor^i) for
 * i = 0 .. floor(log(max_fraction n / min) / log(factor)); none when max_fraction n <= min.
 * Writes them to sizes (at most n + 1) and returns their count. */
static int sv_window_sizes(int n, int smallest, double max_fraction, double factor,
                           double log_factor, double *sizes)
{
    const double largest = max_fraction * (double)n;
    double steps;
    int count = 1;
    if (largest <= (double)smallest) {
        return 0;
    }
    steps = floor(log(largest / (double)smallest) / log_factor);
    sizes[0] = (double)smallest;
    for (double i = 0.0; i <= steps; i += 1.0) {
        const double size = floor((double)smallest * pow(factor, i));
        if (size > sizes[count - 1]) {
            sizes[count++] = size;
        }
    }
    return count;
}
