/* can_probe: checks that a SocketCAN interface passes classic and CAN FD
 * frames without loss or reordering. It loops frames back to itself
 * (CAN_RAW_RECV_OWN_MSGS) on one raw socket with CAN_RAW_FD_FRAMES on.
 *
 * usage: can_probe [N [IFACE [WINDOW]]]   (defaults: 1000 vcan0 64)
 * Sends N classic frames (8 bytes) then N CAN FD frames (64 bytes), each
 * carrying a sequence number and a payload derived from it, keeping at most
 * WINDOW frames in flight so the socket receive queue never overflows.
 * Exit: 0 ok, 1 frame lost/reordered/corrupt, 2 bad usage, 3 socket error.
 */
#define _GNU_SOURCE
#include <errno.h>
#include <linux/can.h>
#include <linux/can/raw.h>
#include <net/if.h>
#include <poll.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/socket.h>
#include <time.h>
#include <unistd.h>

#define CLASSIC_ID 0x123
#define FD_ID 0x12345678u /* extended id, so FD frames also test EFF */

static double now(void) {
  struct timespec ts;
  clock_gettime(CLOCK_MONOTONIC, &ts);
  return ts.tv_sec + ts.tv_nsec / 1e9;
}

static uint8_t pattern(uint32_t seq, int i) { return (uint8_t)(seq * 31u + (unsigned)i * 7u + 1u); }

static void fill(struct canfd_frame *f, int fd, uint32_t seq) {
  memset(f, 0, sizeof *f);
  int len = fd ? CANFD_MAX_DLEN : CAN_MAX_DLEN;
  f->can_id = fd ? (FD_ID | CAN_EFF_FLAG) : CLASSIC_ID;
  f->len = (uint8_t)len;
  if (fd) f->flags = CANFD_BRS;
  memcpy(f->data, &seq, sizeof seq); /* host order: same host reads it */
  for (int i = 4; i < len; i++) f->data[i] = pattern(seq, i);
}

/* Returns 0 if frame `got` (nbytes read) is the expected one, else prints why. */
static int check(const struct canfd_frame *got, ssize_t nbytes, int fd, uint32_t want) {
  struct canfd_frame exp;
  fill(&exp, fd, want);
  size_t mtu = fd ? CANFD_MTU : CAN_MTU;
  if ((size_t)nbytes != mtu) {
    fprintf(stderr, "frame %u: got %zd bytes, want %zu\n", want, nbytes, mtu);
    return -1;
  }
  uint32_t seq;
  memcpy(&seq, got->data, sizeof seq);
  if (got->can_id != exp.can_id || got->len != exp.len) {
    fprintf(stderr, "frame %u: id %#x len %u, want id %#x len %u\n", want, got->can_id,
            got->len, exp.can_id, exp.len);
    return -1;
  }
  if (seq != want) {
    fprintf(stderr, "%s frame: got seq %u, want %u (%s)\n", fd ? "FD" : "classic", seq, want,
            seq > want ? "lost" : "reordered/duplicated");
    return -1;
  }
  if (memcmp(got->data, exp.data, exp.len) != 0) {
    fprintf(stderr, "frame %u: payload corrupt\n", want);
    return -1;
  }
  return 0;
}

/* One phase: N frames of one kind. Returns 0 ok, 1 check failed, 3 socket error. */
static int phase(int s, int fd, uint32_t n, uint32_t window) {
  uint32_t sent = 0, recvd = 0, own = 0;
  double t0 = now();
  while (recvd < n) {
    /* Fill the window; ENOBUFS/EAGAIN just means "read first". */
    while (sent < n && sent - recvd < window) {
      struct canfd_frame f;
      fill(&f, fd, sent);
      ssize_t w = write(s, &f, fd ? CANFD_MTU : CAN_MTU);
      if (w < 0 && (errno == ENOBUFS || errno == EAGAIN)) break;
      if (w < 0) { perror("write"); return 3; }
      sent++;
    }
    struct pollfd p = {.fd = s, .events = POLLIN};
    int r = poll(&p, 1, 2000);
    if (r < 0) { perror("poll"); return 3; }
    if (r == 0) {
      fprintf(stderr, "%s: timeout waiting for frame %u (%u sent): lost\n",
              fd ? "FD" : "classic", recvd, sent);
      return 1;
    }
    /* Drain what is queued. */
    for (;;) {
      struct canfd_frame f;
      struct iovec iov = {.iov_base = &f, .iov_len = sizeof f};
      struct msghdr m = {.msg_iov = &iov, .msg_iovlen = 1};
      ssize_t got = recvmsg(s, &m, MSG_DONTWAIT);
      if (got < 0 && (errno == EAGAIN || errno == EWOULDBLOCK)) break;
      if (got < 0) { perror("recvmsg"); return 3; }
      if (recvd >= sent) { fprintf(stderr, "unexpected extra frame\n"); return 1; }
      if (check(&f, got, fd, recvd) != 0) return 1;
      if (m.msg_flags & MSG_CONFIRM) own++; /* kernel marks our own frames */
      recvd++;
    }
  }
  double dt = now() - t0;
  printf("%-7s sent %u received %u (own %u) in %.3f s: %.0f frames/s\n", fd ? "CAN FD" : "classic",
         sent, recvd, own, dt, dt > 0 ? n / dt : 0.0);
  if (own != n) { fprintf(stderr, "expected all %u frames flagged MSG_CONFIRM\n", n); return 1; }
  return 0;
}

int main(int argc, char **argv) {
  char *end;
  long n = argc > 1 ? strtol(argv[1], &end, 10) : 1000;
  if (argc > 1 && (*end || n <= 0 || n > 100000000)) {
    fprintf(stderr, "usage: %s [N [IFACE [WINDOW]]]  (N: positive frame count)\n", argv[0]);
    return 2;
  }
  const char *ifname = argc > 2 ? argv[2] : "vcan0";
  long window = argc > 3 ? strtol(argv[3], &end, 10) : 64;
  if (argc > 3 && (*end || window <= 0 || window > 10000)) {
    fprintf(stderr, "%s: bad WINDOW '%s'\n", argv[0], argv[3]);
    return 2;
  }

  int s = socket(PF_CAN, SOCK_RAW, CAN_RAW);
  if (s < 0) { perror("socket(PF_CAN)"); return 3; }
  int on = 1;
  if (setsockopt(s, SOL_CAN_RAW, CAN_RAW_FD_FRAMES, &on, sizeof on) < 0) {
    perror("CAN_RAW_FD_FRAMES"); return 3;
  }
  if (setsockopt(s, SOL_CAN_RAW, CAN_RAW_RECV_OWN_MSGS, &on, sizeof on) < 0) {
    perror("CAN_RAW_RECV_OWN_MSGS"); return 3;
  }
  struct sockaddr_can addr = {.can_family = AF_CAN, .can_ifindex = (int)if_nametoindex(ifname)};
  if (addr.can_ifindex == 0) { fprintf(stderr, "no interface %s\n", ifname); return 3; }
  if (bind(s, (struct sockaddr *)&addr, sizeof addr) < 0) { perror("bind"); return 3; }

  printf("can_probe: %s, N=%ld classic + %ld FD frames, window %ld\n", ifname, n, n, window);
  double t0 = now();
  int rc = phase(s, 0, (uint32_t)n, (uint32_t)window);
  if (rc == 0) rc = phase(s, 1, (uint32_t)n, (uint32_t)window);
  double dt = now() - t0;
  close(s);
  if (rc != 0) { printf("can_probe: FAIL\n"); return rc; }
  printf("can_probe: OK, %ld frames in %.3f s (%.0f frames/s)\n", 2 * n, dt, 2 * n / dt);
  return 0;
}
