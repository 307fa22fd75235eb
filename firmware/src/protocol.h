/* LED link protocol and device logic, free of AVR headers so the host unit test compiles it with gcc.
 * The frame format is schemas/led_link.py's (the Python side is the reference; tests compare both). */
#ifndef LMUAV_PROTOCOL_H
#define LMUAV_PROTOCOL_H

#include <stdint.h>

#define LINK_START 0xA5
#define LINK_MAX_BODY 40
#define LINK_MAX_FRAME (LINK_MAX_BODY + 4)
#define LINK_N_LEDS 19
#define LINK_TIMEOUT_MS 2000u
#define LINK_STALL_MS 20u /* a frame whose bytes stop for this long is dropped */
#define LINK_LOST_BRIGHTNESS 32

enum link_type { T_SHOW = 0x01, T_STATUS = 0x02, T_ACK = 0x81, T_STATUS_REPLY = 0x82 };
enum link_mode { M_BOOT = 0, M_CODE = 1, M_NO_FIX = 2, M_STANDBY = 3, M_OFF = 4, M_LINK_LOST = 5 };
enum link_result { R_OK = 0, R_BAD_CRC = 1, R_BAD_LENGTH = 2, R_BAD_TYPE = 3, R_BAD_PAYLOAD = 4 };

typedef struct {
    uint8_t buf[LINK_MAX_FRAME];
    uint8_t pos;
    uint32_t last_byte_ms;
} link_parser_t;

typedef struct {
    link_parser_t parser;
    uint8_t state;      /* enum link_mode: what the LEDs show now */
    uint8_t brightness; /* of the last good SHOW */
    uint8_t symbols[LINK_N_LEDS];
    uint32_t last_show_ms;
    uint32_t boot_ms;
    uint16_t frames_ok;
    uint16_t frames_bad;
    uint8_t refresh; /* set when the LEDs must be re-sent; the caller clears it */
} link_device_t;

uint16_t link_crc16(const uint8_t *data, uint8_t n);
/* Writes a whole frame to out (LINK_MAX_FRAME bytes room); returns its length. */
uint8_t link_build(uint8_t *out, uint8_t type, uint8_t seq, const uint8_t *payload, uint8_t n);

void link_device_init(link_device_t *d, uint32_t now_ms);
/* One received byte. Returns the length of a reply written to reply (0: none). */
uint8_t link_device_rx(link_device_t *d, uint8_t byte, uint32_t now_ms, uint8_t *reply);
/* Time passing: drops stalled partial frames, switches to LINK_LOST after LINK_TIMEOUT_MS. */
void link_device_tick(link_device_t *d, uint32_t now_ms);
/* The frame the device sends once after reset (a STATUS_REPLY with seq 0), so the host sees restarts. */
uint8_t link_device_hello(const link_device_t *d, uint32_t now_ms, uint8_t *reply);
/* GRB bytes for the chain, 3 per LED, in chain order. */
void link_device_render(const link_device_t *d, uint8_t *grb);

#endif
