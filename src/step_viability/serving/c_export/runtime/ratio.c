/* r / d correctly rounded (Python's int / int), for 0 < r < d < 2^63. */
static double sv_ratio(uint64_t r, uint64_t d)
{
    uint64_t mantissa = 0;
    int exponent = 0, round_bit, sticky;
    if (d <= (UINT64_C(1) << 53)) {
        return (double)r / (double)d;
    }
    while (2 * r < d) {
        r *= 2;
        exponent++;
    }
    for (int i = 0; i < 53; i++) {
        r *= 2;
        mantissa *= 2;
        if (r >= d) {
            r -= d;
            mantissa += 1;
        }
        exponent++;
    }
    r *= 2;
    round_bit = r >= d;
    if (round_bit) {
        r -= d;
    }
    sticky = r != 0;
    if (round_bit && (sticky || (mantissa & 1u))) {
        mantissa += 1;
    }
    return ldexp((double)mantissa, -exponent);
}
