/* The host's own real-time floor (bench section 3): a bare absolute-deadline tick loop,
 *   tick HZ SECONDS
 * sleeps to each deadline t0 + k / HZ (clock_nanosleep TIMER_ABSTIME, timer slack 1 ns) and
 * counts the ticks that woke more than one period late, as the emulator's late ticks are
 * counted. Prints {"hz", "ticks", "late", "miss_rate", "max_late_us"}. */
#include <stdio.h>
#include <stdlib.h>
#include <sys/prctl.h>
#include <time.h>

int main(int argc, char **argv) {
    long hz = argc > 1 ? atol(argv[1]) : 1000;
    double secs = argc > 2 ? atof(argv[2]) : 2.0;
    long period = 1000000000L / hz, n = (long)(secs * hz), late = 0, worst = 0;
    prctl(PR_SET_TIMERSLACK, 1UL, 0, 0, 0);
    struct timespec due, now;
    clock_gettime(CLOCK_MONOTONIC, &due);
    for (long k = 0; k < n; k++) {
        due.tv_nsec += period;
        while (due.tv_nsec >= 1000000000L) { due.tv_nsec -= 1000000000L; due.tv_sec++; }
        clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME, &due, NULL);
        clock_gettime(CLOCK_MONOTONIC, &now);
        long l = (now.tv_sec - due.tv_sec) * 1000000000L + (now.tv_nsec - due.tv_nsec);
        if (l > period) late++;
        if (l > worst) worst = l;
    }
    printf("{\"hz\": %ld, \"ticks\": %ld, \"late\": %ld, \"miss_rate\": %.6f, \"max_late_us\": %.1f}\n",
           hz, n, late, (double)late / n, worst / 1e3);
    return 0;
}
