/* Hoare's selection: reorders a so that a[k] is the k-th smallest (0-based), a[0..k) <= a[k]
 * and a(k..n) >= a[k]; returns a[k]. */
static double sv_select(double *a, int n, int k)
{
    int lo = 0, hi = n - 1;
    while (hi > lo) {
        const int mid = lo + (hi - lo) / 2;
        double pivot, swap;
        int i = lo, j = hi;
        if (a[mid] < a[lo]) {
            swap = a[mid]; a[mid] = a[lo]; a[lo] = swap;
        }
        if (a[hi] < a[lo]) {
            swap = a[hi]; a[hi] = a[lo]; a[lo] = swap;
        }
        if (a[hi] < a[mid]) {
            swap = a[hi]; a[hi] = a[mid]; a[mid] = swap;
        }
        pivot = a[mid];
        while (i <= j) {
            while (a[i] < pivot) {
                i++;
            }
            while (a[j] > pivot) {
                j--;
            }
            if (i <= j) {
                swap = a[i]; a[i] = a[j]; a[j] = swap;
                i++;
                j--;
            }
        }
        if (k <= j) {
            hi = j;
        } else if (k >= i) {
            lo = i;
        } else {
            break;
        }
    }
    return a[k];
}
