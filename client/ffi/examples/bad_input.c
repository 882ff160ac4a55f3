/* Bad input through the C ABI, against a running server in namespace argv[1]: every case
 * must come back as its documented code with a message, never a crash. Prints one line per
 * case and exits 1 if any case got another answer. Built and run by tests/tests/c_abi.rs. */
#include <math.h>
#include <stdio.h>
#include <string.h>

#include "lmoe.h"

static int failures = 0;

static void expect(const char *name, lmoe_code got, lmoe_code want) {
  const char *msg = lmoe_last_error();
  int ok = got == want && (want == LMOE_OK || want == LMOE_NOT_YET ? msg[0] == '\0' : msg[0] != '\0');
  printf("%s %s: %s (%s)\n", ok ? "ok" : "FAIL", name, lmoe_code_name(got), msg);
  if (!ok) {
    printf("  wanted %s\n", lmoe_code_name(want));
    failures++;
  }
}

static void expect_status(const char *name, uint32_t got, uint32_t want) {
  int ok = got == want;
  printf("%s %s: status %s\n", ok ? "ok" : "FAIL", name, lmoe_status_name(got));
  if (!ok) {
    printf("  wanted status %s\n", lmoe_status_name(want));
    failures++;
  }
}

int main(int argc, char **argv) {
  if (argc < 2) return 2;
  const char *ns = argv[1];
  const unsigned W = 320, H = 240;
  static uint8_t frame[320 * 240 * 3 + 64];
  static lmoe_chunk chunk;
  lmoe_camera *cam = NULL;
  lmoe_policy *pol = NULL;
  lmoe_control *ctl = NULL;
  uint8_t *px = NULL;
  size_t len = 0;

  /* Opening. */
  expect("camera_open ns NULL", lmoe_camera_open(NULL, 100, &cam), LMOE_ERR_NULL_POINTER);
  expect("camera_open out NULL", lmoe_camera_open(ns, 100, NULL), LMOE_ERR_NULL_POINTER);
  expect("camera_open ns not UTF-8", lmoe_camera_open("\xff\xfe", 100, &cam), LMOE_ERR_NOT_UTF8);
  expect("camera_open max_frame_bytes 0", lmoe_camera_open(ns, 0, &cam), LMOE_ERR_INVALID_ARGUMENT);
  expect("camera_open_named camera NULL", lmoe_camera_open_named(ns, NULL, 100, &cam), LMOE_ERR_NULL_POINTER);
  expect("camera_open_named not a camera name", lmoe_camera_open_named(ns, "a/b", 100, &cam),
         LMOE_ERR_INVALID_ARGUMENT);
  expect("camera_open_named not followed", lmoe_camera_open_named(ns, "side", 100, &cam), LMOE_ERR_NO_SERVER);
  expect("policy_open ns NULL", lmoe_policy_open(NULL, &pol), LMOE_ERR_NULL_POINTER);
  expect("control_open out NULL", lmoe_control_open(ns, NULL), LMOE_ERR_NULL_POINTER);
  expect("camera_open", lmoe_camera_open(ns, sizeof frame - 64, &cam), LMOE_OK);
  expect("policy_open", lmoe_policy_open(ns, &pol), LMOE_OK);
  expect("control_open", lmoe_control_open(ns, &ctl), LMOE_OK);

  /* Frames. */
  expect("loan camera NULL", lmoe_camera_loan(NULL, W, H, W * 3, LMOE_FORMAT_RGB8, &px, &len), LMOE_ERR_NULL_POINTER);
  expect("loan pixels NULL", lmoe_camera_loan(cam, W, H, W * 3, LMOE_FORMAT_RGB8, NULL, &len), LMOE_ERR_NULL_POINTER);
  expect("loan larger than the buffer", lmoe_camera_loan(cam, 640, 480, 640 * 3, LMOE_FORMAT_RGB8, &px, &len),
         LMOE_ERR_TOO_LARGE);
  expect("loan stride below a row", lmoe_camera_loan(cam, W, H, W * 3 - 1, LMOE_FORMAT_RGB8, &px, &len),
         LMOE_ERR_INVALID_ARGUMENT);
  expect("loan unknown pixel format", lmoe_camera_loan(cam, W, H, W * 3, 7, &px, &len), LMOE_ERR_INVALID_ARGUMENT);
  expect("loan zero width", lmoe_camera_loan(cam, 0, H, W * 3, LMOE_FORMAT_RGB8, &px, &len), LMOE_ERR_INVALID_ARGUMENT);
  expect("publish without a loan", lmoe_camera_publish(cam, 0, NULL), LMOE_ERR_STATE);
  expect("publish_copy src NULL", lmoe_camera_publish_copy(cam, W, H, LMOE_FORMAT_RGB8, NULL, W * 3, 0, NULL),
         LMOE_ERR_NULL_POINTER);
  expect("publish_copy src_stride below a row",
         lmoe_camera_publish_copy(cam, W, H, LMOE_FORMAT_RGB8, frame, W * 3 - 3, 0, NULL), LMOE_ERR_INVALID_ARGUMENT);
  expect("publish_copy larger than the buffer",
         lmoe_camera_publish_copy(cam, W, H + 1, LMOE_FORMAT_RGB8, frame, W * 3, 0, NULL), LMOE_ERR_TOO_LARGE);
  expect("loan", lmoe_camera_loan(cam, W, H, W * 3, LMOE_FORMAT_RGB8, &px, &len), LMOE_OK);
  expect("second loan", lmoe_camera_loan(cam, W, H, W * 3, LMOE_FORMAT_RGB8, &px, &len), LMOE_ERR_STATE);
  expect("publish_copy while loaned", lmoe_camera_publish_copy(cam, W, H, LMOE_FORMAT_RGB8, frame, W * 3, 0, NULL),
         LMOE_ERR_STATE);
  memset(px, 90, len);
  lmoe_published pub;
  expect("publish", lmoe_camera_publish(cam, 0, &pub), LMOE_OK);

  /* Requests refused before they leave the process. */
  float proprio[LMOE_MAX_PROPRIO + 1] = {0};
  lmoe_request req;
  memset(&req, 0, sizeof req);
  req.proprio = proprio;
  req.proprio_len = 7;
  req.instruction = "pick up the red block";
  req.instruction_len = strlen(req.instruction);
  expect("send policy NULL", lmoe_policy_send(NULL, &req, NULL), LMOE_ERR_NULL_POINTER);
  expect("send request NULL", lmoe_policy_send(pol, NULL, NULL), LMOE_ERR_NULL_POINTER);
  req.proprio = NULL;
  expect("send proprio NULL with a length", lmoe_policy_send(pol, &req, NULL), LMOE_ERR_NULL_POINTER);
  req.proprio = proprio;
  req.proprio_len = LMOE_MAX_PROPRIO + 1;
  expect("send proprio too long", lmoe_policy_send(pol, &req, NULL), LMOE_ERR_INVALID_ARGUMENT);
  req.proprio_len = 7;
  proprio[2] = NAN;
  expect("send NaN proprio", lmoe_policy_send(pol, &req, NULL), LMOE_ERR_INVALID_ARGUMENT);
  proprio[2] = 0;
  req.instruction = "pick \xc3\x28 up";
  req.instruction_len = 9;
  expect("send instruction not UTF-8", lmoe_policy_send(pol, &req, NULL), LMOE_ERR_NOT_UTF8);
  req.instruction_len = LMOE_MAX_INSTRUCTION + 1;
  expect("send instruction too long", lmoe_policy_send(pol, &req, NULL), LMOE_ERR_INVALID_ARGUMENT);
  req.instruction = "pick up the red block";
  req.instruction_len = strlen(req.instruction);
  expect("poll chunk NULL", lmoe_policy_poll(pol, 1000000000u, NULL), LMOE_ERR_NULL_POINTER);
  expect("poll with nothing outstanding", lmoe_policy_poll(pol, 1000000000u, &chunk), LMOE_NOT_YET);

  /* Requests the server refuses: the answer carries its status. */
  const uint64_t T = 60000000000ull;
  req.proprio_len = 3;
  expect("request wrong proprio length", lmoe_policy_request(pol, &req, T, &chunk), LMOE_OK);
  expect_status("  server's answer", chunk.status, LMOE_STATUS_BAD_PROPRIO);
  printf("  message: %s\n", chunk.error);
  if (chunk.error[0] == '\0') failures++;
  req.proprio_len = 7;
  req.instruction_len = 0;
  expect("request empty instruction", lmoe_policy_request(pol, &req, T, &chunk), LMOE_OK);
  expect_status("  server's answer", chunk.status, LMOE_STATUS_BAD_INSTRUCTION);
  req.instruction_len = strlen(req.instruction);
  req.camera = "../act";
  expect("send camera not a name", lmoe_policy_send(pol, &req, NULL), LMOE_ERR_INVALID_ARGUMENT);
  req.camera = "side";
  expect("request camera not followed", lmoe_policy_request(pol, &req, T, &chunk), LMOE_OK);
  expect_status("  server's answer", chunk.status, LMOE_STATUS_BAD_REQUEST);
  req.camera = NULL;
  req.action_period_ns = 20000000u;
  expect("request valid", lmoe_policy_request(pol, &req, T, &chunk), LMOE_OK);
  expect_status("  server's answer", chunk.status, LMOE_STATUS_OK);
  if (chunk.action_period_ns != 20000000u || chunk.n_cameras != 1 || chunk.camera_names[0][0] != '\0' ||
      chunk.camera_sequences[0] != chunk.frame_sequence) {
    printf("FAIL chunk's period %llu and cameras %u\n", (unsigned long long)chunk.action_period_ns, chunk.n_cameras);
    failures++;
  } else {
    printf("ok chunk echoes the period and names the default stream\n");
  }
  req.action_period_ns = 0;

  /* Real-time chunking: refused before sending, refused by the server, then held rows. */
  lmoe_rtc_info info;
  expect("last_rtc after a plain chunk", lmoe_policy_last_rtc(pol, &info), LMOE_NOT_YET);
  expect("last_rtc info NULL", lmoe_policy_last_rtc(pol, NULL), LMOE_ERR_NULL_POINTER);
  float prefix[4 * 7];
  for (int i = 0; i < 4 * 7; i++) prefix[i] = 0.05f * (float)(i % 7) - 0.1f;
  lmoe_rtc rtc;
  memset(&rtc, 0, sizeof rtc);
  rtc.prefix = prefix;
  rtc.prefix_rows = 4;
  rtc.prefix_dim = 7;
  rtc.delay = 5;
  expect("send_rtc rtc NULL", lmoe_policy_send_rtc(pol, &req, NULL, NULL), LMOE_ERR_NULL_POINTER);
  expect("send_rtc delay over the prefix", lmoe_policy_send_rtc(pol, &req, &rtc, NULL), LMOE_ERR_INVALID_ARGUMENT);
  rtc.delay = 2;
  rtc.prefix_dim = LMOE_MAX_ACTION_DIM + 1;
  expect("send_rtc prefix too wide", lmoe_policy_send_rtc(pol, &req, &rtc, NULL), LMOE_ERR_INVALID_ARGUMENT);
  rtc.prefix_dim = 7;
  rtc.prefix = NULL;
  expect("send_rtc prefix NULL with rows", lmoe_policy_send_rtc(pol, &req, &rtc, NULL), LMOE_ERR_NULL_POINTER);
  rtc.prefix = prefix;
  prefix[3] = NAN;
  expect("send_rtc NaN prefix", lmoe_policy_send_rtc(pol, &req, &rtc, NULL), LMOE_ERR_INVALID_ARGUMENT);
  prefix[3] = 0;
  rtc.prefix_dim = 5; /* whole rows, but not the server's action_dim */
  expect("send_rtc wrong width", lmoe_policy_send_rtc(pol, &req, &rtc, NULL), LMOE_OK);
  expect("wait for it", lmoe_policy_wait(pol, T, T, &chunk), LMOE_OK);
  expect_status("  server's answer", chunk.status, LMOE_STATUS_BAD_REQUEST);
  printf("  message: %s\n", chunk.error);
  rtc.prefix_dim = 7;
  expect("send_rtc valid", lmoe_policy_send_rtc(pol, &req, &rtc, NULL), LMOE_OK);
  expect("wait for it", lmoe_policy_wait(pol, T, T, &chunk), LMOE_OK);
  expect_status("  server's answer", chunk.status, LMOE_STATUS_OK);
  expect("last_rtc after an RTC chunk", lmoe_policy_last_rtc(pol, &info), LMOE_OK);
  double held = 0;
  for (int i = 0; i < 2 * 7; i++) held = fmax(held, fabs((double)chunk.actions[i] - prefix[i]));
  printf("%s rtc held %u rows from row %u of %u, max diff %g\n", info.delay == 2 && info.offset == 0 && held < 1e-4 ?
         "ok" : "FAIL", info.delay, info.offset, info.prefix_rows, held);
  /* No execution horizon: the overlap is the delay's rows, so 2 of the 4 sent are used. */
  if (info.delay != 2 || info.offset != 0 || info.prefix_rows != 2 || held >= 1e-4) failures++;
  expect("request valid again", lmoe_policy_request(pol, &req, T, &chunk), LMOE_OK);
  expect("last_rtc after a plain chunk again", lmoe_policy_last_rtc(pol, &info), LMOE_NOT_YET);

  /* Control. */
  lmoe_server_status st;
  lmoe_swap_result sw;
  expect("status out NULL", lmoe_control_status(ctl, T, NULL), LMOE_ERR_NULL_POINTER);
  expect("swap path NULL", lmoe_control_swap(ctl, NULL, 1, T, &sw), LMOE_ERR_NULL_POINTER);
  expect("swap path not UTF-8", lmoe_control_swap(ctl, "/tmp/\xff.safetensors", 1, T, &sw), LMOE_ERR_NOT_UTF8);
  expect("swap missing file", lmoe_control_swap(ctl, "/nonexistent/x.safetensors", 1, T, &sw), LMOE_OK);
  printf("  first %s final %s: %s\n", lmoe_status_name(sw.first_status), lmoe_status_name(sw.final_status),
         sw.message);
  if (sw.first_status == LMOE_STATUS_OK || (sw.first_status == LMOE_STATUS_ACCEPTED && sw.final_status == LMOE_STATUS_OK))
    failures++;
  expect("status", lmoe_control_status(ctl, T, &st), LMOE_OK);
  expect_status("  server's status", st.status, LMOE_STATUS_OK);
  if (st.live_version != 1) {
    printf("FAIL the refused swap changed the live version to %llu\n", (unsigned long long)st.live_version);
    failures++;
  }

  /* Freeing NULL is a no-op; names of unknown codes are still strings. */
  lmoe_camera_free(NULL);
  lmoe_policy_free(NULL);
  lmoe_control_free(NULL);
  printf("unknown code name: %s; unknown status name: %s\n", lmoe_code_name(12345), lmoe_status_name(777));
  lmoe_camera_free(cam);
  lmoe_policy_free(pol);
  lmoe_control_free(ctl);
  printf("%d failures\n", failures);
  return failures ? 1 : 0;
}
