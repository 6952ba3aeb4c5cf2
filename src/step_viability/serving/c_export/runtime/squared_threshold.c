/* advanced._squared_thresholds: the largest s with fl(sqrt(s)) <= r, so that s <= t exactly when
 * sqrt(s) <= r in floating point. */
static double sv_squared_threshold(double radius)
{
    double t = radius * radius;
    while (sqrt(t) > radius) {
        t = nextafter(t, 0.0);
    }
    while (sqrt(nextafter(t, INFINITY)) <= radius) {
        t = nextafter(t, INFINITY);
    }
    return t;
}

static int sv_compare_first(const void *a, const void *b)
{
    const double x = *(const double *)a, y = *(const double *)b;
    return (x > y) - (x < y);
}
