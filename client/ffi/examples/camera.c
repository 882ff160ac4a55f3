/* An example camera driver in C on liblmoe_c: what a vendor SDK's frame callback becomes.
 *
 *   camera --namespace NS [--width W --height H] [--fps F] [--frames N]
 *          [--raw FILE [--src-stride S]]
 *
 * Without --raw it renders a synthetic moving gradient straight into a loaned shared-memory
 * buffer (lmoe_camera_loan + lmoe_camera_publish: no copy). With --raw it reads a frame of
 * tightly packed RGB bytes (W*H*3) into a "vendor" buffer whose rows are --src-stride bytes
 * apart (padding, as SDKs hand out) and copies it in with lmoe_camera_publish_copy.
 * It waits for a server (retrying LMOE_ERR_NO_SERVER), stops on SIGINT/SIGTERM or after N
 * frames (0: forever), and prints one line per second: frames sent, last sequence. */
#define _POSIX_C_SOURCE 200809L /* nanosleep */
#include <signal.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>

#include "lmoe.h"

static volatile sig_atomic_t stop = 0;
static void on_signal(int sig) { (void)sig; stop = 1; }

static void sleep_until(uint64_t t_ns) {
  uint64_t now = lmoe_monotonic_ns();
  if (t_ns <= now) return;
  uint64_t d = t_ns - now;
  struct timespec ts = {(time_t)(d / 1000000000u), (long)(d % 1000000000u)};
  nanosleep(&ts, NULL);
}

static int fail(const char *what, lmoe_code c) {
  fprintf(stderr, "camera: %s: %s: %s\n", what, lmoe_code_name(c), lmoe_last_error());
  return 1;
}

int main(int argc, char **argv) {
  const char *ns = "lmoe", *raw = NULL;
  unsigned width = 640, height = 480;
  size_t src_stride = 0;
  double fps = 30.0;
  long frames = 0;
  for (int i = 1; i + 1 < argc; i += 2) {
    if (!strcmp(argv[i], "--namespace")) ns = argv[i + 1];
    else if (!strcmp(argv[i], "--width")) width = (unsigned)atoi(argv[i + 1]);
    else if (!strcmp(argv[i], "--height")) height = (unsigned)atoi(argv[i + 1]);
    else if (!strcmp(argv[i], "--fps")) fps = atof(argv[i + 1]);
    else if (!strcmp(argv[i], "--frames")) frames = atol(argv[i + 1]);
    else if (!strcmp(argv[i], "--raw")) raw = argv[i + 1];
    else if (!strcmp(argv[i], "--src-stride")) src_stride = (size_t)atol(argv[i + 1]);
    else { fprintf(stderr, "camera: unknown option %s\n", argv[i]); return 2; }
  }
  if (lmoe_abi_version() != LMOE_ABI_VERSION) {
    fprintf(stderr, "camera: liblmoe_c ABI %u, header %u\n", lmoe_abi_version(), LMOE_ABI_VERSION);
    return 1;
  }
  signal(SIGINT, on_signal);
  signal(SIGTERM, on_signal);

  uint8_t *vendor = NULL; /* the "SDK's" buffer, rows src_stride apart */
  if (raw) {
    if (src_stride < (size_t)width * 3) src_stride = (size_t)width * 3;
    FILE *f = fopen(raw, "rb");
    if (!f) { perror(raw); return 1; }
    vendor = calloc(src_stride, height);
    for (unsigned y = 0; y < height; y++) {
      if (fread(vendor + y * src_stride, 1, (size_t)width * 3, f) != (size_t)width * 3) {
        fprintf(stderr, "camera: %s is shorter than %ux%u RGB\n", raw, width, height);
        return 1;
      }
    }
    fclose(f);
  }

  lmoe_camera *cam = NULL;
  lmoe_code c;
  while ((c = lmoe_camera_open(ns, (size_t)width * 3 * height, &cam)) == LMOE_ERR_NO_SERVER && !stop)
    sleep_until(lmoe_monotonic_ns() + 100000000u);
  if (c != LMOE_OK) return stop ? 0 : fail("open", c);

  uint64_t period = (uint64_t)(1e9 / fps), start = lmoe_monotonic_ns(), last_report = start;
  lmoe_published pub = {0, 0, 0};
  long sent = 0;
  while (!stop && (frames == 0 || sent < frames)) {
    sleep_until(start + (uint64_t)sent * period);
    if (raw) {
      c = lmoe_camera_publish_copy(cam, width, height, LMOE_FORMAT_RGB8, vendor, src_stride, 0, &pub);
      if (c != LMOE_OK) return fail("publish_copy", c);
    } else {
      uint8_t *px = NULL;
      size_t len = 0;
      c = lmoe_camera_loan(cam, width, height, width * 3, LMOE_FORMAT_RGB8, &px, &len);
      if (c != LMOE_OK) return fail("loan", c);
      for (unsigned y = 0; y < height; y++) {
        uint8_t *row = px + (size_t)y * width * 3;
        for (unsigned x = 0; x < width; x++) {
          row[3 * x] = (uint8_t)(x + sent);
          row[3 * x + 1] = (uint8_t)y;
          row[3 * x + 2] = (uint8_t)(x ^ y);
        }
      }
      c = lmoe_camera_publish(cam, 0, &pub);
      if (c != LMOE_OK) return fail("publish", c);
    }
    sent++;
    if (pub.publish_ns - last_report >= 1000000000u) {
      last_report = pub.publish_ns;
      printf("frames %ld sequence %llu\n", sent, (unsigned long long)pub.sequence);
      fflush(stdout);
    }
  }
  printf("frames %ld sequence %llu\n", sent, (unsigned long long)pub.sequence);
  lmoe_camera_free(cam);
  free(vendor);
  return 0;
}
