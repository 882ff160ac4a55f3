/* The lmoe wire's protocol version, bounds and status codes, included by lmoe_wire.h and
 * the C ABI's lmoe.h. Generated from lmoe-schema; do not edit:
 * `LMOE_BLESS=1 cargo test -p lmoe-schema c_limits` rewrites it. */
#ifndef LMOE_LIMITS_H
#define LMOE_LIMITS_H

#define LMOE_PROTOCOL_VERSION 5
#define LMOE_MAX_PROPRIO 32
#define LMOE_MAX_INSTRUCTION 512
#define LMOE_MAX_HORIZON 64
#define LMOE_MAX_ACTION_DIM 16
#define LMOE_MAX_ACTIONS (LMOE_MAX_HORIZON * LMOE_MAX_ACTION_DIM)
#define LMOE_MAX_DDIM_STEPS 32
#define LMOE_MAX_EXPERTS 16
#define LMOE_MAX_ERROR 256
#define LMOE_MAX_PATH 1024
#define LMOE_MAX_RECORD_TEXT 192
#define LMOE_MAX_HISTORY 16
#define LMOE_MAX_CAMERAS 4
#define LMOE_MAX_CAMERA_NAME 32
#define LMOE_MAX_HEADS_NAME 32
#define LMOE_MAX_HEAD_SETS 8
#define LMOE_MAX_FRAME_SIDE 16384

/* Status codes (ActionChunk.status, ControlResponse.status, LoadRecord.status). Which
 * request gets which is listed in docs/wire.md; the error text says why. */
#define LMOE_STATUS_OK 0u
#define LMOE_STATUS_ACCEPTED 1u
#define LMOE_STATUS_NO_FRAME 10u
#define LMOE_STATUS_STALE_FRAME 11u
#define LMOE_STATUS_BAD_FRAME 12u
#define LMOE_STATUS_BAD_PROPRIO 20u
#define LMOE_STATUS_BAD_INSTRUCTION 21u
#define LMOE_STATUS_BAD_REQUEST 22u
#define LMOE_STATUS_PROTOCOL_MISMATCH 23u
#define LMOE_STATUS_MODEL_FAILURE 30u
#define LMOE_STATUS_UNKNOWN_OPERATION 40u
#define LMOE_STATUS_BAD_CHECKPOINT 41u
#define LMOE_STATUS_PATH_NOT_ALLOWED 42u
#define LMOE_STATUS_SWAP_BUSY 43u
#define LMOE_STATUS_SHUTTING_DOWN 50u
#define LMOE_STATUS_INTERNAL 51u
#define LMOE_STATUS_UNREACHABLE 52u

#endif
