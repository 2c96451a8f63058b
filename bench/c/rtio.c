/* The host's I/O floor for a real-time emulator (bench section 3):
 *   rtio HZ SECONDS GROUP PORT
 * an absolute-deadline tick loop that does an emulator's I/O each tick: drain the answers that
 * came (without blocking), send two 100-byte sensor datagrams to a partner process that answers
 * every second one (the controller). Late: a tick woken more than one period after its
 * deadline, as the emulator's late ticks are counted. Run it inside a private network
 * namespace with the loopback multicast route. Prints {"hz", "ticks", "late", "miss_rate",
 * "max_late_us", "answers"}. */
#include <arpa/inet.h>
#include <netinet/in.h>
#include <signal.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/prctl.h>
#include <sys/socket.h>
#include <sys/wait.h>
#include <time.h>
#include <unistd.h>

static int member(const char *group, int port) {
    int s = socket(AF_INET, SOCK_DGRAM, 0), one = 1;
    unsigned char ttl = 0; /* never onto a network */
    struct sockaddr_in a = {.sin_family = AF_INET, .sin_port = htons((unsigned short)port)};
    struct ip_mreq m;
    a.sin_addr.s_addr = htonl(INADDR_ANY);
    setsockopt(s, SOL_SOCKET, SO_REUSEADDR, &one, sizeof one);
    if (bind(s, (struct sockaddr *)&a, sizeof a) != 0) { perror("bind"); exit(1); }
    m.imr_multiaddr.s_addr = inet_addr(group);
    m.imr_interface.s_addr = htonl(INADDR_ANY);
    if (setsockopt(s, IPPROTO_IP, IP_ADD_MEMBERSHIP, &m, sizeof m) != 0) { perror("join"); exit(1); }
    setsockopt(s, IPPROTO_IP, IP_MULTICAST_TTL, &ttl, sizeof ttl);
    return s;
}

int main(int argc, char **argv) {
    long hz = argc > 1 ? atol(argv[1]) : 1000;
    double secs = argc > 2 ? atof(argv[2]) : 2.0;
    const char *group = argc > 3 ? argv[3] : "239.74.163.10";
    int port = argc > 4 ? atoi(argv[4]) : 43150;
    long period = 1000000000L / hz, n = (long)(secs * hz), late = 0, worst = 0, answers = 0;
    struct sockaddr_in emu = {.sin_family = AF_INET}, ctl;
    char buf[256];
    emu.sin_addr.s_addr = inet_addr(group);
    ctl = emu;
    emu.sin_port = htons((unsigned short)port);
    ctl.sin_port = htons((unsigned short)(port + 1));
    memset(buf, 's', sizeof buf);
    int s = member(group, port);
    pid_t pid = fork();
    if (pid == 0) { /* the partner: answers every second sensor datagram */
        int c = member(group, port + 1);
        struct timeval tv = {2, 0};
        long k = 0;
        prctl(PR_SET_PDEATHSIG, SIGKILL);
        setsockopt(c, SOL_SOCKET, SO_RCVTIMEO, &tv, sizeof tv);
        while (k < 2 * n && recv(c, buf, sizeof buf, 0) > 0 && buf[0] != 'q')
            if (++k % 2 == 0) sendto(c, buf, 100, 0, (struct sockaddr *)&emu, sizeof emu);
        _exit(0);
    }
    struct timespec pause = {0, 100000000}, due, now;
    nanosleep(&pause, NULL);
    prctl(PR_SET_TIMERSLACK, 1UL, 0, 0, 0);
    clock_gettime(CLOCK_MONOTONIC, &due);
    for (long k = 0; k < n; k++) {
        while (recv(s, buf, sizeof buf, MSG_DONTWAIT) > 0) answers++;
        buf[0] = 's';
        sendto(s, buf, 100, 0, (struct sockaddr *)&ctl, sizeof ctl);
        sendto(s, buf, 100, 0, (struct sockaddr *)&ctl, sizeof ctl);
        due.tv_nsec += period;
        while (due.tv_nsec >= 1000000000L) { due.tv_nsec -= 1000000000L; due.tv_sec++; }
        clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME, &due, NULL);
        clock_gettime(CLOCK_MONOTONIC, &now);
        long l = (now.tv_sec - due.tv_sec) * 1000000000L + (now.tv_nsec - due.tv_nsec);
        if (l > period) late++;
        if (l > worst) worst = l;
    }
    buf[0] = 'q';
    sendto(s, buf, 100, 0, (struct sockaddr *)&ctl, sizeof ctl);
    waitpid(pid, NULL, 0);
    printf("{\"hz\": %ld, \"ticks\": %ld, \"late\": %ld, \"miss_rate\": %.6f, \"max_late_us\": %.1f, "
           "\"answers\": %ld}\n", hz, n, late, (double)late / n, worst / 1e3, answers);
    return 0;
}
