/* Index of value in the ascending table[0..count), -1 when absent. */
static int sv_find(const int *table, int count, int value)
{
    int lo = 0, hi = count - 1;
    while (lo <= hi) {
        const int mid = lo + (hi - lo) / 2;
        if (table[mid] == value) {
            return mid;
        }
        if (table[mid] < value) {
            lo = mid + 1;
        } else {
            hi = mid - 1;
        }
    }
    return -1;
}
