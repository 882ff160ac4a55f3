/* An example robot loop in C on liblmoe_c: a fixed-rate control loop that asks the policy
 * server for action chunks without ever blocking a tick, and executes them aligned to the
 * ticks that passed during inference.
 *
 *   robot --namespace NS --instruction TEXT [--proprio a,b,...] [--period-ms P]
 *         [--chunks N] [--seed S] [--deadline-ms D] [--request-at R] [--rtc | --forecast]
 *         [--camera NAME] [--heads NAME]
 *
 * Alignment (the real-time issue's rule): a chunk's row 0 belongs to the tick at which its
 * request was sent. The loop counts the ticks actually consumed until the chunk arrives
 * (d) and starts executing at row d; a chunk that arrives after its last row (d >= horizon)
 * is dropped and counted. A new request goes out when at most R rows are left (default:
 * half of n_action_steps), so the next chunk is usually there before the queue runs dry.
 *
 * --rtc: real-time chunking. Each request carries the live chunk's rows not yet executed
 * (row 0 is this tick's) and the last chunk's d as the delay; the server holds that many
 * rows of the new chunk to them, so the arm runs the same rows whichever chunk it is on.
 * Each OK line then says what was held and how far the held rows are from those sent.
 *
 * --forecast: ask for each chunk from where the arm will be when the chunk lands. The arm
 * here is a position-controlled one that reaches each commanded row within the tick (its
 * state is the last row executed; --proprio before the first), so when proprio and action
 * have the same size the forecast is the last queued row that runs before the answer: the
 * lead is the last round trip in ticks. The new chunk's row 0 is meant for the landing tick
 * (request tick + lead): an answer that comes early waits while the queue runs on, a late
 * one starts at row d - lead. Each OK line then says the lead, the row it started at and
 * the proprio sent.
 *
 * Every answer is one JSON line on stdout: OK chunks with all their rows (so a test can
 * compare them with `lmoe infer`), refusals with the server's status, and transport errors
 * with the library's code ("LMOE_ERR_SERVER_GONE", "LMOE_ERR_TIMEOUT", ...). Errors never
 * stop the loop: a killed server is waited out and a restarted one found again. It exits 0
 * after N OK chunks (0: run until SIGINT/SIGTERM), with a summary line. */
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

/* Messages are plain text: print them as a JSON string's contents. */
static void print_text(const char *m) {
  for (; *m; m++) putchar(*m == '"' || *m == '\\' || (unsigned char)*m < 0x20 ? '\'' : *m);
}

static void print_error(const char *op, lmoe_code c) {
  printf("{\"error\":\"%s\",\"op\":\"%s\",\"message\":\"", lmoe_code_name(c), op);
  print_text(lmoe_last_error());
  printf("\"}\n");
  fflush(stdout);
}

int main(int argc, char **argv) {
  const char *ns = "lmoe", *instruction = "pick up the red block", *proprio_text = NULL, *camera = NULL,
             *heads = NULL;
  double period_ms = 20.0;
  long want_chunks = 0, request_at = -1;
  uint64_t seed = 0, deadline_ms = 2000;
  int has_seed = 0, rtc = 0, forecast = 0;
  for (int i = 1; i < argc; i += 2) {
    if (!strcmp(argv[i], "--rtc")) { rtc = 1; i--; continue; }
    if (!strcmp(argv[i], "--forecast")) { forecast = 1; i--; continue; }
    if (i + 1 >= argc) { fprintf(stderr, "robot: %s needs a value\n", argv[i]); return 2; }
    if (!strcmp(argv[i], "--namespace")) ns = argv[i + 1];
    else if (!strcmp(argv[i], "--instruction")) instruction = argv[i + 1];
    else if (!strcmp(argv[i], "--camera")) camera = argv[i + 1];
    else if (!strcmp(argv[i], "--heads")) heads = argv[i + 1];
    else if (!strcmp(argv[i], "--proprio")) proprio_text = argv[i + 1];
    else if (!strcmp(argv[i], "--period-ms")) period_ms = atof(argv[i + 1]);
    else if (!strcmp(argv[i], "--chunks")) want_chunks = atol(argv[i + 1]);
    else if (!strcmp(argv[i], "--seed")) { seed = strtoull(argv[i + 1], NULL, 10); has_seed = 1; }
    else if (!strcmp(argv[i], "--deadline-ms")) deadline_ms = strtoull(argv[i + 1], NULL, 10);
    else if (!strcmp(argv[i], "--request-at")) request_at = atol(argv[i + 1]);
    else { fprintf(stderr, "robot: unknown option %s\n", argv[i]); return 2; }
  }
  if (rtc && forecast) { fprintf(stderr, "robot: --rtc and --forecast are two ways to ask; choose one\n"); return 2; }
  signal(SIGINT, on_signal);
  signal(SIGTERM, on_signal);

  lmoe_control *control = NULL;
  lmoe_policy *policy = NULL;
  lmoe_code c = lmoe_control_open(ns, &control);
  if (c == LMOE_OK) c = lmoe_policy_open(ns, &policy);
  if (c != LMOE_OK) { print_error("open", c); return 1; }

  /* The server says what a request must carry. */
  lmoe_server_status st;
  while ((c = lmoe_control_status(control, 1000000000u, &st)) != LMOE_OK && !stop) {
    if (c != LMOE_ERR_NO_SERVER && c != LMOE_ERR_TIMEOUT) { print_error("status", c); return 1; }
    sleep_until(lmoe_monotonic_ns() + 100000000u);
  }
  if (stop) return 0;
  float proprio[LMOE_MAX_PROPRIO] = {0};
  size_t proprio_len = st.proprio_dim;
  if (proprio_text) {
    const char *p = proprio_text;
    for (size_t i = 0; i < proprio_len && *p; i++) {
      char *end;
      proprio[i] = strtof(p, &end);
      p = (*end == ',') ? end + 1 : end;
    }
  }
  if (request_at < 0) request_at = st.n_action_steps / 2;

  lmoe_request req;
  memset(&req, 0, sizeof req);
  req.proprio = proprio;
  req.proprio_len = proprio_len;
  req.instruction = instruction;
  req.instruction_len = strlen(instruction);
  req.camera = camera;
  req.heads = heads;

  static lmoe_chunk chunk, live; /* 4 KB of actions each: not on the stack */
  static float sent_prefix[LMOE_MAX_ACTIONS]; /* the prefix of the outstanding RTC request */
  static lmoe_chunk next;                     /* --forecast: an answer waiting for its tick */
  float arm[LMOE_MAX_PROPRIO], sent_proprio[LMOE_MAX_PROPRIO];
  long lead = 0, sent_lead = 0, next_at = -1; /* --forecast: ticks ahead; next's start tick */
  memcpy(arm, proprio, sizeof arm);
  memcpy(sent_proprio, proprio, sizeof sent_proprio);
  lmoe_rtc_info held;
  long last_d = 0, inpainted = 0;
  long tick = 0, request_tick = -1, row = 0, rows = 0, ok = 0, dropped = 0, refused = 0, errors = 0;
  long executed = 0, idle_ticks = 0, next_try = 0;
  uint64_t n_sent = 0, period = (uint64_t)(period_ms * 1e6), start = lmoe_monotonic_ns();
  while (!stop && (want_chunks == 0 || ok < want_chunks)) {
    sleep_until(start + (uint64_t)tick * period);
    /* Collect an answer, if one came. */
    c = lmoe_policy_poll(policy, deadline_ms * 1000000u, &chunk);
    if (c == LMOE_OK) {
      long d = tick - request_tick;
      request_tick = -1;
      if (chunk.status != LMOE_STATUS_OK) {
        refused++;
        printf("{\"request_id\":%llu,\"status\":\"%s\",\"message\":\"", (unsigned long long)chunk.request_id,
               lmoe_status_name(chunk.status));
        print_text(chunk.error);
        printf("\"}\n");
      } else if (d - (forecast ? sent_lead : 0) >= (long)chunk.horizon) {
        dropped++;
        printf("{\"request_id\":%llu,\"status\":\"dropped\",\"d\":%ld}\n", (unsigned long long)chunk.request_id, d);
      } else {
        ok++;
        if (lmoe_policy_last_rtc(policy, &held) == LMOE_OK) {
          /* The held rows against the prefix sent: equal up to the normaliser's rounding. */
          double diff = 0;
          for (uint32_t r = 0; r < held.delay; r++)
            for (uint32_t j = 0; j < chunk.action_dim; j++) {
              double e = chunk.actions[(held.offset + r) * chunk.action_dim + j] - sent_prefix[r * chunk.action_dim + j];
              if (e < 0) e = -e;
              if (e > diff) diff = e;
            }
          inpainted += held.delay > 0;
          printf("{\"rtc_offset\":%u,\"rtc_delay\":%u,\"rtc_prefix_rows\":%u,\"held_max_diff\":%.9g,", held.offset,
                 held.delay, held.prefix_rows, diff);
        } else {
          printf("{");
        }
        long start_row = d;
        if (forecast) {
          /* Row 0 is for tick request + lead: late by d - lead, or early and waiting. */
          start_row = d > sent_lead ? d - sent_lead : 0;
          printf("\"lead\":%ld,\"start_row\":%ld,\"waits\":%ld,\"proprio\":[", sent_lead, start_row,
                 d < sent_lead ? sent_lead - d : 0);
          for (size_t j = 0; j < proprio_len; j++) printf(j ? ",%.9g" : "%.9g", sent_proprio[j]);
          printf("],");
        }
        if (forecast && d < sent_lead) {
          next = chunk;
          next_at = tick + (sent_lead - d);
        } else {
          live = chunk;
          row = start_row;
          rows = chunk.horizon;
          next_at = -1;
        }
        last_d = d;
        printf("\"request_id\":%llu,\"status\":\"ok\",\"seed\":%llu,\"frame_sequence\":%llu,\"camera\":\"%s\","
               "\"heads\":\"%s\",\"action_period_ns\":%llu,\"checkpoint_version\":%llu,\"d\":%ld,\"latency_us\":%llu,\"actions\":[",
               (unsigned long long)chunk.request_id, (unsigned long long)(seed + n_sent - 1),
               (unsigned long long)chunk.frame_sequence, chunk.n_cameras ? chunk.camera_names[0] : "", chunk.heads,
               (unsigned long long)chunk.action_period_ns, (unsigned long long)chunk.checkpoint_version, d,
               (unsigned long long)((chunk.received_ns - chunk.stamps.request_sent_ns) / 1000));
        for (uint32_t r = 0; r < chunk.horizon; r++) {
          printf(r ? ",[" : "[");
          for (uint32_t j = 0; j < chunk.action_dim; j++)
            printf(j ? ",%.9g" : "%.9g", chunk.actions[r * chunk.action_dim + j]);
          printf("]");
        }
        printf("]}\n");
      }
      fflush(stdout);
    } else if (c != LMOE_NOT_YET) {
      /* A lost request (timeout, server gone): report, keep the loop running. */
      errors++;
      request_tick = -1;
      print_error("poll", c);
    }
    /* Ask for the next chunk early enough. */
    if (request_tick < 0 && next_at < 0 && rows - row <= request_at && tick >= next_try) {
      req.has_noise_seed = (uint32_t)has_seed;
      req.action_period_ns = period;
      req.noise_seed = seed + n_sent;
      if (forecast) {
        /* The arm after the queued rows that run before the answer (the last round trip). */
        lead = last_d;
        memcpy(sent_proprio, arm, sizeof sent_proprio);
        long ahead = rows - row < lead ? rows - row : lead;
        if (ahead > 0 && (size_t)live.action_dim == proprio_len)
          memcpy(sent_proprio, &live.actions[(row + ahead - 1) * live.action_dim], proprio_len * sizeof(float));
        req.proprio = sent_proprio;
        sent_lead = lead;
      }
      if (rtc && row < rows) {
        lmoe_rtc pre;
        memset(&pre, 0, sizeof pre);
        pre.prefix_dim = live.action_dim;
        pre.prefix_rows = (size_t)(rows - row);
        memcpy(sent_prefix, &live.actions[row * live.action_dim], pre.prefix_rows * pre.prefix_dim * sizeof(float));
        pre.prefix = sent_prefix;
        pre.delay = (uint32_t)(last_d < (long)pre.prefix_rows ? last_d : (long)pre.prefix_rows);
        pre.action_period_ns = period;
        c = lmoe_policy_send_rtc(policy, &req, &pre, NULL);
      } else {
        c = lmoe_policy_send(policy, &req, NULL);
      }
      if (c == LMOE_OK) {
        request_tick = tick;
        n_sent++;
      } else {
        errors++;
        print_error("send", c);
        next_try = tick + (long)(100.0 / period_ms) + 1; /* back off ~100 ms */
      }
    }
    /* An early answer's tick has come: switch to its row 0. */
    if (next_at >= 0 && tick >= next_at) {
      live = next;
      row = 0;
      rows = next.horizon;
      next_at = -1;
    }
    /* Execute this tick's row (a real driver sends it to the arm here; this arm reaches it). */
    if (row < rows) {
      executed++;
      if ((size_t)live.action_dim == proprio_len)
        memcpy(arm, &live.actions[row * live.action_dim], proprio_len * sizeof(float));
      row++;
    } else {
      idle_ticks++;
    }
    tick++;
  }
  printf("{\"summary\":true,\"ok\":%ld,\"dropped\":%ld,\"refused\":%ld,\"errors\":%ld,\"executed\":%ld,"
         "\"idle_ticks\":%ld,\"ticks\":%ld,\"inpainted\":%ld}\n", ok, dropped, refused, errors, executed, idle_ticks,
         tick, inpainted);
  lmoe_policy_free(policy);
  lmoe_control_free(control);
  return 0;
}
