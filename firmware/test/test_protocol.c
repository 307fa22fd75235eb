/* Host unit test of the protocol and device logic (gcc, no AVR). Exit status 0 = all passed. */
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "../src/protocol.h"

static int failures, checks;
#define CHECK(cond)                                                                  \
    do {                                                                             \
        checks++;                                                                    \
        if (!(cond)) {                                                               \
            failures++;                                                              \
            fprintf(stderr, "%s:%d: check failed: %s\n", __FILE__, __LINE__, #cond); \
        }                                                                            \
    } while (0)

static uint8_t reply[LINK_MAX_FRAME];
static uint8_t last_reply[LINK_MAX_FRAME];
static uint8_t last_len;

/* Feed bytes; keep the last reply; return how many replies came. */
static int feed(link_device_t *d, const uint8_t *bytes, int n, uint32_t now)
{
    int replies = 0;
    for (int i = 0; i < n; i++) {
        uint8_t len = link_device_rx(d, bytes[i], now, reply);
        if (len) {
            memcpy(last_reply, reply, len);
            last_len = len;
            replies++;
        }
    }
    return replies;
}

static uint8_t show(uint8_t *out, uint8_t seq, uint8_t mode, uint8_t brightness, const uint8_t *symbols)
{
    uint8_t payload[2 + LINK_N_LEDS];
    payload[0] = mode;
    payload[1] = brightness;
    memcpy(payload + 2, symbols, LINK_N_LEDS);
    return link_build(out, T_SHOW, seq, payload, sizeof payload);
}

static void expect_ack(uint8_t seq, uint8_t result, uint8_t state)
{
    CHECK(last_len == 8);
    CHECK(last_reply[0] == LINK_START && last_reply[1] == 4 && last_reply[2] == T_ACK);
    CHECK(last_reply[3] == seq);
    CHECK(last_reply[4] == result);
    CHECK(last_reply[5] == state);
    uint16_t crc = (uint16_t)((last_reply[6] << 8) | last_reply[7]);
    CHECK(crc == link_crc16(last_reply + 1, 5));
}

static const uint8_t SYMBOLS[LINK_N_LEDS] = {0, 1, 0, 2, 2, 3, 1, 1, 1, 0, 2, 1, 0, 3, 3, 1, 3, 2, 2};

static void expect_code(const link_device_t *d, const uint8_t *symbols, uint8_t b)
{
    uint8_t grb[3 * LINK_N_LEDS];
    static const uint8_t colour[4][3] = {{1, 1, 1}, {0, 1, 0}, {1, 0, 0}, {0, 0, 1}};
    link_device_render(d, grb);
    for (int i = 0; i < LINK_N_LEDS; i++)
        for (int c = 0; c < 3; c++)
            CHECK(grb[3 * i + c] == colour[symbols[i]][c] * b);
}

static void test_crc(void)
{
    CHECK(link_crc16((const uint8_t *)"123456789", 9) == 0x29B1);
}

static void test_show_and_corrupt(void)
{
    link_device_t d;
    uint8_t frame[LINK_MAX_FRAME];
    link_device_init(&d, 0);
    CHECK(d.state == M_BOOT && d.refresh);
    uint8_t n = show(frame, 7, M_CODE, 200, SYMBOLS);
    CHECK(n == 27);
    CHECK(feed(&d, frame, n, 10) == 1);
    expect_ack(7, R_OK, M_CODE);
    expect_code(&d, SYMBOLS, 200);
    CHECK(d.frames_ok == 1);

    /* every single-byte corruption of a frame is refused and leaves the pattern as it was */
    uint8_t other[LINK_N_LEDS];
    for (int i = 0; i < LINK_N_LEDS; i++)
        other[i] = (uint8_t)((SYMBOLS[i] + 1) % 4);
    for (int pos = 1; pos < 27; pos++) {
        n = show(frame, 8, M_CODE, 100, other);
        frame[pos] ^= 0x10;
        d.refresh = 0;
        feed(&d, frame, n, 20);
        link_device_tick(&d, 200); /* flush a frame left open by a corrupted length */
        expect_code(&d, SYMBOLS, 200);
        CHECK(d.refresh == 0);
        CHECK(d.state == M_CODE);
    }
    n = show(frame, 9, M_CODE, 100, other);
    CHECK(feed(&d, frame, n, 300) == 1);
    expect_ack(9, R_OK, M_CODE);
    expect_code(&d, other, 100);
}

static void test_nak_reasons(void)
{
    link_device_t d;
    uint8_t frame[LINK_MAX_FRAME];
    uint8_t bad_symbols[LINK_N_LEDS];
    link_device_init(&d, 0);
    memcpy(bad_symbols, SYMBOLS, sizeof bad_symbols);
    bad_symbols[5] = 4;
    uint8_t n = show(frame, 1, M_CODE, 10, bad_symbols);
    feed(&d, frame, n, 1);
    expect_ack(1, R_BAD_PAYLOAD, M_BOOT);
    n = show(frame, 2, 9, 10, SYMBOLS);
    feed(&d, frame, n, 1);
    expect_ack(2, R_BAD_PAYLOAD, M_BOOT);
    n = show(frame, 3, M_CODE, 0, SYMBOLS);
    feed(&d, frame, n, 1);
    expect_ack(3, R_BAD_PAYLOAD, M_BOOT);
    n = link_build(frame, 0x33, 4, SYMBOLS, 3);
    feed(&d, frame, n, 1);
    expect_ack(4, R_BAD_TYPE, M_BOOT);
    n = link_build(frame, T_SHOW, 5, SYMBOLS, 5);
    feed(&d, frame, n, 1);
    expect_ack(5, R_BAD_PAYLOAD, M_BOOT);
    const uint8_t bad_len[] = {LINK_START, 200};
    feed(&d, bad_len, 2, 1);
    expect_ack(0xFF, R_BAD_LENGTH, M_BOOT);
    CHECK(d.frames_bad == 6 && d.frames_ok == 0);

    n = link_build(frame, T_STATUS, 6, NULL, 0);
    CHECK(feed(&d, frame, n, 3500) == 1);
    CHECK(last_reply[2] == T_STATUS_REPLY && last_reply[3] == 6 && last_reply[1] == 9);
    CHECK(last_reply[4] == M_BOOT);
    CHECK(last_reply[7] == 0 && last_reply[8] == 6); /* frames_bad */
    CHECK(last_reply[9] == 0 && last_reply[10] == 3); /* uptime s */
}

static void test_garbage_and_stall(void)
{
    link_device_t d;
    uint8_t frame[LINK_MAX_FRAME];
    link_device_init(&d, 0);
    const uint8_t noise[] = {0x00, 0x13, 0xFF, 0x42, 0x5A};
    CHECK(feed(&d, noise, sizeof noise, 1) == 0);
    uint8_t n = show(frame, 11, M_NO_FIX, 64, SYMBOLS);
    CHECK(feed(&d, frame, n, 2) == 1);
    expect_ack(11, R_OK, M_NO_FIX);
    /* a frame cut off mid-way (cable pulled) is dropped after the stall time; the next one is good */
    n = show(frame, 12, M_CODE, 64, SYMBOLS);
    CHECK(feed(&d, frame, 10, 100) == 0);
    link_device_tick(&d, 100 + LINK_STALL_MS - 1);
    CHECK(d.parser.pos == 10);
    link_device_tick(&d, 100 + LINK_STALL_MS);
    CHECK(d.parser.pos == 0);
    CHECK(feed(&d, frame, n, 200) == 1);
    expect_ack(12, R_OK, M_CODE);
}

static void test_patterns_and_timeout(uint32_t t0)
{
    link_device_t d;
    uint8_t frame[LINK_MAX_FRAME], grb[3 * LINK_N_LEDS];
    link_device_init(&d, t0);
    link_device_render(&d, grb);
    for (int i = 0; i < 3 * LINK_N_LEDS; i++)
        CHECK(grb[i] == 0);
    uint8_t n = show(frame, 1, M_NO_FIX, 100, SYMBOLS);
    feed(&d, frame, n, t0 + 10);
    link_device_render(&d, grb);
    CHECK(grb[0] == 50 && grb[1] == 100 && grb[2] == 0);
    for (int i = 3; i < 3 * LINK_N_LEDS; i++)
        CHECK(grb[i] == 0);
    n = show(frame, 2, M_STANDBY, 100, SYMBOLS);
    feed(&d, frame, n, t0 + 20);
    link_device_render(&d, grb);
    CHECK(grb[0] == 100 && grb[1] == 0 && grb[2] == 100);
    n = show(frame, 3, M_CODE, 100, SYMBOLS);
    feed(&d, frame, n, t0 + 30);
    d.refresh = 0;
    link_device_tick(&d, t0 + 30 + LINK_TIMEOUT_MS - 1);
    CHECK(d.state == M_CODE && !d.refresh);
    link_device_tick(&d, t0 + 30 + LINK_TIMEOUT_MS);
    CHECK(d.state == M_LINK_LOST && d.refresh);
    link_device_render(&d, grb);
    CHECK(grb[0] == 0 && grb[1] == LINK_LOST_BRIGHTNESS && grb[2] == LINK_LOST_BRIGHTNESS);
    for (int i = 3; i < 3 * LINK_N_LEDS; i++)
        CHECK(grb[i] == 0);
    /* a STATUS request is not a SHOW: the link stays lost */
    n = link_build(frame, T_STATUS, 4, NULL, 0);
    feed(&d, frame, n, t0 + 3000);
    CHECK(d.state == M_LINK_LOST);
    n = show(frame, 5, M_CODE, 100, SYMBOLS);
    feed(&d, frame, n, t0 + 3100);
    expect_ack(5, R_OK, M_CODE);
    expect_code(&d, SYMBOLS, 100);
}

int main(void)
{
    test_crc();
    test_show_and_corrupt();
    test_nak_reasons();
    test_garbage_and_stall();
    test_patterns_and_timeout(0);
    test_patterns_and_timeout(0xFFFFFF00u); /* millis() wraps after 49 days */
    printf("protocol tests: %d checks, %d failures\n", checks, failures);
    return failures ? 1 : 0;
}
