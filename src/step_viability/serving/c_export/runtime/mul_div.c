/* floor(a m / d) and its remainder, exactly, for a <= d < 2^63 and 0 <= m < 2^32. */
static uint64_t sv_mul_div(uint64_t a, uint64_t m, uint64_t d, uint64_t *remainder)
{
    uint64_t quotient = 0, rem = 0;
    for (int bit = 31; bit >= 0; bit--) {
        quotient <<= 1;
        rem <<= 1;
        if (rem >= d) {
            rem -= d;
            quotient += 1;
        }
        if ((m >> bit) & 1u) {
            rem += a;
            if (rem >= d) {
                rem -= d;
                quotient += 1;
            }
        }
    }
    *remainder = rem;
    return quotient;
}
