#include "protocol.h"

#include <string.h>

uint16_t link_crc16(const uint8_t *data, uint8_t n)
{
    uint16_t crc = 0xFFFF;
    while (n--) {
        crc ^= (uint16_t)(*data++) << 8;
        for (uint8_t i = 0; i < 8; i++)
            crc = (crc & 0x8000) ? (uint16_t)((crc << 1) ^ 0x1021) : (uint16_t)(crc << 1);
    }
    return crc;
}

uint8_t link_build(uint8_t *out, uint8_t type, uint8_t seq, const uint8_t *payload, uint8_t n)
{
    out[0] = LINK_START;
    out[1] = (uint8_t)(n + 2);
    out[2] = type;
    out[3] = seq;
    if (n)
        memcpy(out + 4, payload, n);
    uint16_t crc = link_crc16(out + 1, (uint8_t)(n + 3));
    out[4 + n] = (uint8_t)(crc >> 8);
    out[5 + n] = (uint8_t)crc;
    return (uint8_t)(n + 6);
}

void link_device_init(link_device_t *d, uint32_t now_ms)
{
    memset(d, 0, sizeof *d);
    d->state = M_BOOT;
    d->last_show_ms = now_ms;
    d->boot_ms = now_ms;
    d->refresh = 1;
}

static uint8_t ack(link_device_t *d, uint8_t seq, uint8_t result, uint8_t *reply)
{
    uint8_t payload[2] = {result, d->state};
    return link_build(reply, T_ACK, seq, payload, 2);
}

static uint8_t status_reply(const link_device_t *d, uint8_t seq, uint32_t now_ms, uint8_t *reply)
{
    uint16_t up = (uint16_t)((now_ms - d->boot_ms) / 1000u);
    uint8_t p[7] = {d->state, (uint8_t)(d->frames_ok >> 8), (uint8_t)d->frames_ok,
                    (uint8_t)(d->frames_bad >> 8), (uint8_t)d->frames_bad, (uint8_t)(up >> 8), (uint8_t)up};
    return link_build(reply, T_STATUS_REPLY, seq, p, 7);
}

uint8_t link_device_hello(const link_device_t *d, uint32_t now_ms, uint8_t *reply)
{
    return status_reply(d, 0, now_ms, reply);
}

static uint8_t bad(link_device_t *d, uint8_t seq, uint8_t result, uint8_t *reply)
{
    d->frames_bad++;
    return ack(d, seq, result, reply);
}

/* A frame with a good CRC: body = LEN TYPE SEQ PAYLOAD. */
static uint8_t handle(link_device_t *d, const uint8_t *body, uint32_t now_ms, uint8_t *reply)
{
    uint8_t n = (uint8_t)(body[0] - 2), type = body[1], seq = body[2];
    const uint8_t *p = body + 3;
    if (type == T_STATUS)
        return n == 0 ? status_reply(d, seq, now_ms, reply) : bad(d, seq, R_BAD_PAYLOAD, reply);
    if (type != T_SHOW)
        return bad(d, seq, R_BAD_TYPE, reply);
    if (n != 2 + LINK_N_LEDS)
        return bad(d, seq, R_BAD_PAYLOAD, reply);
    uint8_t mode = p[0], brightness = p[1];
    if (mode < M_CODE || mode > M_OFF || brightness == 0)
        return bad(d, seq, R_BAD_PAYLOAD, reply);
    for (uint8_t i = 0; i < LINK_N_LEDS; i++)
        if (p[2 + i] > 3)
            return bad(d, seq, R_BAD_PAYLOAD, reply);
    d->state = mode;
    d->brightness = brightness;
    memcpy(d->symbols, p + 2, LINK_N_LEDS);
    d->last_show_ms = now_ms;
    d->frames_ok++;
    d->refresh = 1;
    return ack(d, seq, R_OK, reply);
}

uint8_t link_device_rx(link_device_t *d, uint8_t byte, uint32_t now_ms, uint8_t *reply)
{
    link_parser_t *ps = &d->parser;
    if (ps->pos == 0) {
        if (byte == LINK_START) {
            ps->buf[ps->pos++] = byte;
            ps->last_byte_ms = now_ms;
        }
        return 0;
    }
    ps->buf[ps->pos++] = byte;
    ps->last_byte_ms = now_ms;
    if (ps->pos == 2) {
        if (byte < 2 || byte > LINK_MAX_BODY) {
            ps->pos = 0;
            return bad(d, 0xFF, R_BAD_LENGTH, reply);
        }
        return 0;
    }
    uint8_t len = ps->buf[1];
    if (ps->pos < (uint8_t)(len + 4))
        return 0;
    ps->pos = 0;
    uint16_t got = (uint16_t)((ps->buf[2 + len] << 8) | ps->buf[3 + len]);
    if (got != link_crc16(ps->buf + 1, (uint8_t)(len + 1)))
        return bad(d, ps->buf[3], R_BAD_CRC, reply);
    return handle(d, ps->buf + 1, now_ms, reply);
}

void link_device_tick(link_device_t *d, uint32_t now_ms)
{
    if (d->parser.pos && now_ms - d->parser.last_byte_ms >= LINK_STALL_MS) {
        d->parser.pos = 0;
        d->frames_bad++;
    }
    if (d->state != M_LINK_LOST && now_ms - d->last_show_ms >= LINK_TIMEOUT_MS) {
        d->state = M_LINK_LOST;
        d->refresh = 1;
    }
}

static void put(uint8_t *grb, uint8_t g, uint8_t r, uint8_t b)
{
    grb[0] = g;
    grb[1] = r;
    grb[2] = b;
}

void link_device_render(const link_device_t *d, uint8_t *grb)
{
    uint8_t b = d->brightness;
    memset(grb, 0, 3 * LINK_N_LEDS);
    switch (d->state) {
    case M_CODE:
        for (uint8_t i = 0; i < LINK_N_LEDS; i++) {
            uint8_t *led = grb + 3 * i;
            switch (d->symbols[i]) {
            case 0: put(led, b, b, b); break; /* white */
            case 1: put(led, 0, b, 0); break; /* red */
            case 2: put(led, b, 0, 0); break; /* green */
            default: put(led, 0, 0, b); break; /* blue */
            }
        }
        break;
    /* Not-a-code states light the direction LED alone, in a colour outside the code alphabet. */
    case M_NO_FIX: put(grb, (uint8_t)(b / 2), b, 0); break;                           /* amber */
    case M_STANDBY: put(grb, b, 0, b); break;                                         /* cyan */
    case M_LINK_LOST: put(grb, 0, LINK_LOST_BRIGHTNESS, LINK_LOST_BRIGHTNESS); break; /* magenta */
    default: break;                                                                   /* BOOT, OFF: dark */
    }
}
