/* lmoe wire contract, protocol version 3 (LMOE_PROTOCOL_VERSION): a C mirror of the Rust
 * crate lmoe-schema.
 *
 * Every struct is plain old data with no implicit padding, little-endian. The structs are in
 * lmoe_wire_types.h, generated from the Rust types (with their docs); the iceoryx2 type name
 * a C peer must register for a struct is "lmoe::" and its name (struct ActRequest:
 * "lmoe::ActRequest"). Every struct's size, alignment and field offsets are published in
 * docs/wire-layout.md. This file holds what the structs do not: the services, their
 * settings and the conventions, each constant checked against the Rust crate by
 * tests/tests/wire_mirrors.rs. docs/wire.md is the prose contract: who creates what, each
 * status, the real-time chunking placement. */
#ifndef LMOE_WIRE_H
#define LMOE_WIRE_H

#include <stdint.h>

/* The protocol version, every bound (LMOE_MAX_*) and every status code (LMOE_STATUS_*). */
#include "lmoe_limits.h"

/* The largest |value| of proprio the server accepts (robot units); beyond it, or non-finite:
 * BAD_PROPRIO. */
#define LMOE_PROPRIO_ABS_MAX 1.0e6f

/* Pixel formats. */
#define LMOE_PIXEL_RGB8 1u
#define LMOE_PIXEL_BGR8 2u

/* ActRequest.frame_selector */
#define LMOE_FRAME_LATEST 0u
#define LMOE_FRAME_AT_LEAST 1u

/* ActionChunk.backbone_precision and .heads_precision, ControlResponse.backbone_precision, HeadSetInfo.precision */
#define LMOE_PRECISION_F32 0u
#define LMOE_PRECISION_BF16 1u
#define LMOE_PRECISION_INT8 2u

/* Control operations. */
#define LMOE_OP_STATUS 1u
#define LMOE_OP_SWAP 2u

/* Status codes (ActionChunk.status, ControlResponse.status, LoadRecord.status): LMOE_STATUS_*
 * in lmoe_limits.h; UNREACHABLE is set by a bridge when no server answered in time. */

/* Services of namespace NS (1 to 64 characters of [A-Za-z0-9_-], parts joined by '/').
 * The policy server CREATES all six (and "NS/frames/<camera>" for each camera it follows)
 * with the settings below; every other peer only OPENS them, requesting no settings
 * (iceoryx2 then checks each type's name, size and alignment, and the messaging pattern),
 * and retries while they do not exist (no server yet). Never create them yourself: the
 * creator's settings bind everyone.
 *
 *   "NS/frames"       publish-subscribe; payload: slice of uint8_t (iceoryx2 type name
 *                     "u8"), user header FrameHeader; stride * height bytes, row-major.
 *                     The default camera's stream; a named camera publishes on
 *                     "NS/frames/<camera>" (1 to LMOE_MAX_CAMERA_NAME of [A-Za-z0-9_-]),
 *                     with the same types and settings, where the server follows it.
 *                     A camera publisher sets initial_max_slice_len to its largest frame
 *                     in bytes; with iceoryx2's static allocation strategy (what lmoe's
 *                     cameras use) a larger loan fails: publish smaller frames freely,
 *                     recreate the publisher for a larger one. The server accepts frames
 *                     of any size up to LMOE_MAX_FRAME_SIDE a side, changing per frame.
 *   "NS/act"          request-response ActRequest -> ActionChunk; request and response
 *                     headers are iceoryx2's unit type "()".
 *   "NS/act_rtc"      request-response ActRequestRtc -> ActionChunkRtc (headers "()"),
 *                     real-time chunking, with the settings of "NS/act" (LMOE_ACT_*),
 *                     counted separately; notify LMOE_WAKE_ACT after sending, and the
 *                     server notifies LMOE_WAKE_ACT after answering, as on "NS/act".
 *   "NS/control"      request-response ControlRequest -> ControlResponse (headers "()").
 *                     A swap gets two responses: ACCEPTED with a ticket at once, then a
 *                     final one (final_response = 1); status gets one final response.
 *   "NS/server_wake"  event: notify it after publishing a frame or sending a request, with
 *                     the ids below, or the server sees it only at its next 250 ms tick.
 *   "NS/client_wake"  event: the server notifies LMOE_WAKE_ACT after each act response
 *                     and LMOE_WAKE_CONTROL after each control response (to every client:
 *                     check your own pending responses). */
#define LMOE_WAKE_FRAME 1u
#define LMOE_WAKE_ACT 2u
#define LMOE_WAKE_CONTROL 3u
#define LMOE_WAKE_MAX_EVENT_ID 8u

/* The server's settings (what it creates the services with). */
#define LMOE_FRAME_SUBSCRIBER_BUFFER 2u    /* safe overflow on: old frames are overwritten */
#define LMOE_FRAME_SUBSCRIBER_BORROWED 2u
#define LMOE_FRAME_MAX_SUBSCRIBERS 4u
#define LMOE_FRAME_MAX_PUBLISHERS 2u
#define LMOE_FRAME_HISTORY 0u
#define LMOE_ACT_MAX_CLIENTS 16u           /* on act and on act_rtc, each */
#define LMOE_MAX_SERVERS 1u                /* act, act_rtc and control */
#define LMOE_ACT_MAX_ACTIVE_PER_CLIENT 4u  /* also the server's per-client budget */
#define LMOE_CONTROL_MAX_CLIENTS 8u
#define LMOE_CONTROL_MAX_ACTIVE_PER_CLIENT 2u
#define LMOE_CONTROL_RESPONSE_BUFFER 4u
#define LMOE_MAX_NODES 32u                 /* per service; also listeners, notifiers */

/* Field conventions: every message carries protocol = LMOE_PROTOCOL_VERSION; request_id
 * is the client's own (unique per client; the response echoes it); stamps are
 * CLOCK_MONOTONIC ns, the same clock in every process of a host, and a frame stamped more
 * than LMOE_FUTURE_TOLERANCE_NS after the server's clock is refused (BAD_FRAME);
 * max_frame_age_ns = 0 means the server's bound; has_noise_seed = 0 lets the server draw
 * the noise, 1 seeds it with noise_seed, and any other value is BAD_REQUEST. ActionChunk.actions holds horizon rows of action_dim values, row-major;
 * gate[step][expert] holds n_steps rows of n_experts gate probabilities; experts[step] is
 * the top-1 expert of each DDIM step. An instruction is UTF-8, at most LMOE_MAX_INSTRUCTION
 * bytes, and at most 77 CLIP tokens with start and end (BAD_INSTRUCTION beyond). The
 * checkpoint's proprio_dim is what proprio_len must be: a request with another length is
 * answered BAD_PROPRIO with the expected length in the error text, and so is a value that
 * is not finite or whose magnitude is over LMOE_PROPRIO_ABS_MAX. camera (camera_len bytes)
 * names a stream the server follows: 1 to LMOE_MAX_CAMERA_NAME of [A-Za-z0-9_-]; another
 * spelling, or a camera the server does not follow, is BAD_REQUEST naming those it does. */
#define LMOE_FUTURE_TOLERANCE_NS 1000000u

/* Real-time chunking, on the service NS/act_rtc (beside NS/act, which is unchanged).
 * prefix holds prefix_rows rows of prefix_dim values (the previous chunk's rows not yet
 * executed, robot units; row i is meant for the tick i ticks after prefix_start_ns). The
 * server places the prefix on the chunk's rows: with P = request.action_period_ns and both P
 * and prefix_start_ns non-zero, j0 = floor((capture_ns - prefix_start_ns) / P) + 1 (floor
 * towards minus infinity); j0 <= 0 puts prefix row 0 at chunk row offset = -j0, and j0 > 0
 * drops the prefix's first j0 rows (ticks before the chunk's row 0) with offset 0; either
 * stamp 0: j0 = 0. It holds the next `delay` rows to the prefix, blends the rest of the
 * overlap (at most horizon - execution_horizon rows; 0: no blended rows, the overlap is the
 * delay's rows) and leaves later rows free. BAD_REQUEST: delay > prefix_rows, prefix_dim
 * other than the checkpoint's action_dim, prefix_rows over LMOE_MAX_HORIZON,
 * execution_horizon over the horizon or delay over horizon - execution_horizon, or a
 * non-finite value in any of the prefix's rows. */

/* The wire's structs. */
#include "lmoe_wire_types.h"

#endif /* LMOE_WIRE_H */
