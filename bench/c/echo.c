/* The C floor of a two-process round trip on one multicast group (bench section 2):
 *   echo server GROUP PORT        answer every datagram whose first byte is 1 with byte 2
 *   echo client GROUP PORT N      N round trips, prints round trips per second
 * Both bind the group's port (SO_REUSEPORT); own datagrams loop back and are skipped. */
#include <arpa/inet.h>
#include <netinet/in.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/socket.h>
#include <sys/time.h>
#include <time.h>
#include <unistd.h>

static int open_group(const char *group, int port) {
    int s = socket(AF_INET, SOCK_DGRAM, 0), one = 1;
    setsockopt(s, SOL_SOCKET, SO_REUSEADDR, &one, sizeof one);
    setsockopt(s, SOL_SOCKET, SO_REUSEPORT, &one, sizeof one);
    struct sockaddr_in a = {.sin_family = AF_INET, .sin_port = htons(port)};
    if (bind(s, (struct sockaddr *)&a, sizeof a) < 0) { perror("bind"); exit(2); }
    struct ip_mreq m = {.imr_interface.s_addr = htonl(INADDR_ANY)};
    inet_pton(AF_INET, group, &m.imr_multiaddr);
    if (setsockopt(s, IPPROTO_IP, IP_ADD_MEMBERSHIP, &m, sizeof m) < 0) { perror("join"); exit(2); }
    struct timeval tv = {.tv_sec = 5};
    setsockopt(s, SOL_SOCKET, SO_RCVTIMEO, &tv, sizeof tv);
    return s;
}

int main(int argc, char **argv) {
    if (argc < 4) { fprintf(stderr, "usage: echo server|client GROUP PORT [N]\n"); return 2; }
    int s = open_group(argv[2], atoi(argv[3]));
    struct sockaddr_in to = {.sin_family = AF_INET, .sin_port = htons(atoi(argv[3]))};
    inet_pton(AF_INET, argv[2], &to.sin_addr);
    unsigned char buf[64] = {0};
    if (!strcmp(argv[1], "server")) {
        for (;;) {
            ssize_t n = recv(s, buf, sizeof buf, 0);
            if (n <= 0 || buf[0] == 9) return 0;
            if (buf[0] == 1) { buf[0] = 2; sendto(s, buf, 16, 0, (struct sockaddr *)&to, sizeof to); }
        }
    }
    long n = argc > 4 ? atol(argv[4]) : 10000;
    for (int tries = 0;; tries++) {  /* until the server answers */
        buf[0] = 1; sendto(s, buf, 16, 0, (struct sockaddr *)&to, sizeof to);
        struct timeval tv = {.tv_usec = 50000};
        setsockopt(s, SOL_SOCKET, SO_RCVTIMEO, &tv, sizeof tv);
        ssize_t r; int ok = 0;
        while ((r = recv(s, buf, sizeof buf, 0)) > 0) if (buf[0] == 2) { ok = 1; break; }
        if (ok) break;
        if (tries > 200) { fprintf(stderr, "no echo server\n"); return 1; }
    }
    struct timespec t0, t1;
    clock_gettime(CLOCK_MONOTONIC, &t0);
    for (long i = 0; i < n; i++) {
        buf[0] = 1; sendto(s, buf, 16, 0, (struct sockaddr *)&to, sizeof to);
        for (;;) {
            if (recv(s, buf, sizeof buf, 0) <= 0) { fprintf(stderr, "echo lost\n"); return 1; }
            if (buf[0] == 2) break;
        }
    }
    clock_gettime(CLOCK_MONOTONIC, &t1);
    double dt = (t1.tv_sec - t0.tv_sec) + (t1.tv_nsec - t0.tv_nsec) * 1e-9;
    buf[0] = 9; sendto(s, buf, 16, 0, (struct sockaddr *)&to, sizeof to);
    printf("{\"round_trips\": %ld, \"seconds\": %.6f, \"per_s\": %.1f}\n", n, dt, n / dt);
    return 0;
}
