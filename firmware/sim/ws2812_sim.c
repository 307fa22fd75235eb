/* Runs the LED firmware in simavr: feeds its UART, decodes the WS2812 waveform on PD6 into GRB bytes.
 *
 *   ws2812_sim FIRMWARE.elf            commands on stdin (simulated time, as fast as the host runs):
 *       send HEX...   queue bytes for the UART input (taken at line speed, honouring the UART's XOFF)
 *       run MS        run MS milliseconds of simulated time, then print "ok T_US"
 *       quit
 *   ws2812_sim FIRMWARE.elf --pty      bridge the UART to a new pseudo-terminal, in real time; prints
 *                                      "pty PATH" and runs until stdin closes; a "reset" line on stdin
 *                                      resets the MCU.
 *
 * Output lines (stdout): "leds T_US NBYTES HEX TIMING_ERRORS" on each WS2812 latch (low >= 50 us),
 * "tx T_US HEX" for UART bytes the firmware sent (script mode), "ok T_US WDTCSR" (watchdog register, hex).
 * TIMING_ERRORS counts pulses outside the WS2812 windows (T0H 0.19-0.5 us, T1H 0.56-1.0 us, bit period
 * 1.0-1.5 us within a byte) and a bit count that is no whole number of bytes.
 */
#define _DEFAULT_SOURCE
#include <errno.h>
#include <fcntl.h>
#include <poll.h>
#include <pty.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <termios.h>
#include <time.h>
#include <unistd.h>

#include <avr_ioport.h>
#include <avr_uart.h>
#include <sim_avr.h>
#include <sim_elf.h>
#include <sim_irq.h>

#define F_CPU 16000000ull
#define CYC_US(c) ((double)(c) * 1e6 / F_CPU)
#define LATCH_CYCLES (50ull * F_CPU / 1000000ull)
#define MAX_BYTES 512
#define WDTCSR_ADDR 0x60 /* ATmega328P watchdog control register (data space) */

static avr_t *avr;

/* WS2812 decoder */
static avr_cycle_count_t last_rise, last_fall;
static int pin_high;
static uint8_t bytes[MAX_BYTES];
static int nbits, timing_errors;

static void flush_leds(void)
{
    if (!nbits)
        return;
    if (nbits % 8)
        timing_errors++;
    printf("leds %.1f %d ", CYC_US(last_fall), nbits / 8);
    for (int i = 0; i < nbits / 8; i++)
        printf("%02x", bytes[i]);
    printf(" %d\n", timing_errors);
    fflush(stdout);
    nbits = 0;
    timing_errors = 0;
    memset(bytes, 0, sizeof bytes);
}

static void pin_changed(struct avr_irq_t *irq, uint32_t value, void *param)
{
    (void)irq;
    (void)param;
    avr_cycle_count_t now = avr->cycle;
    if (value && !pin_high) {
        if (nbits && now - last_fall >= LATCH_CYCLES)
            flush_leds();
        if (nbits && (now - last_rise < 16 || now - last_rise > 24) && nbits % 8)
            timing_errors++; /* bit period within a byte outside 1.0..1.5 us */
        last_rise = now;
        pin_high = 1;
    } else if (!value && pin_high) {
        avr_cycle_count_t high = now - last_rise;
        int bit = high >= 9; /* 0.56 us */
        if (bit ? (high < 9 || high > 16) : (high < 3 || high > 8))
            timing_errors++;
        if (nbits < 8 * MAX_BYTES) {
            if (bit)
                bytes[nbits / 8] |= (uint8_t)(0x80 >> (nbits % 8));
            nbits++;
        }
        last_fall = now;
        pin_high = 0;
    }
}

/* UART */
static uint8_t in_queue[65536];
static size_t in_head, in_tail;
static int uart_xoff;
static avr_irq_t *uart_in;
static int pty_master = -1;
static uint8_t tx_buf[4096];
static size_t tx_len;

static void uart_out(struct avr_irq_t *irq, uint32_t value, void *param)
{
    (void)irq;
    (void)param;
    uint8_t byte = (uint8_t)value;
    if (pty_master >= 0) {
        if (write(pty_master, &byte, 1) < 0 && errno != EAGAIN && errno != EIO)
            perror("pty write");
    } else if (tx_len < sizeof tx_buf) {
        tx_buf[tx_len++] = byte;
    }
}

static void uart_xon_cb(struct avr_irq_t *irq, uint32_t value, void *param)
{
    (void)irq; (void)value; (void)param;
    uart_xoff = 0;
}

static void uart_xoff_cb(struct avr_irq_t *irq, uint32_t value, void *param)
{
    (void)irq; (void)value; (void)param;
    uart_xoff = 1;
}

static void pump_uart(void)
{
    while (!uart_xoff && in_tail != in_head) {
        avr_raise_irq(uart_in, in_queue[in_tail]);
        in_tail = (in_tail + 1) % sizeof in_queue;
    }
}

static void queue_byte(uint8_t b)
{
    size_t next = (in_head + 1) % sizeof in_queue;
    if (next != in_tail) {
        in_queue[in_head] = b;
        in_head = next;
    }
}

static int step(void)
{
    pump_uart();
    int state = avr_run(avr);
    if (state == cpu_Done || state == cpu_Crashed) {
        fprintf(stderr, "ws2812_sim: firmware stopped (state %d) at %.1f us\n", state, CYC_US(avr->cycle));
        return -1;
    }
    if (nbits && !pin_high && avr->cycle - last_fall >= LATCH_CYCLES)
        flush_leds();
    return 0;
}

static int run_for(double ms)
{
    avr_cycle_count_t end = avr->cycle + (avr_cycle_count_t)(ms * F_CPU / 1000.0);
    while (avr->cycle < end)
        if (step() < 0)
            return -1;
    if (tx_len) {
        printf("tx %.1f ", CYC_US(avr->cycle));
        for (size_t i = 0; i < tx_len; i++)
            printf("%02x", tx_buf[i]);
        printf("\n");
        tx_len = 0;
    }
    printf("ok %.1f %02x\n", CYC_US(avr->cycle), avr->data[WDTCSR_ADDR]);
    fflush(stdout);
    return 0;
}

static int script_mode(void)
{
    char line[70000];
    while (fgets(line, sizeof line, stdin)) {
        if (!strncmp(line, "send ", 5)) {
            for (char *p = line + 5; p[0] && p[1]; ) {
                if (p[0] == ' ' || p[0] == '\n') { p++; continue; }
                unsigned v;
                if (sscanf(p, "%2x", &v) != 1) {
                    fprintf(stderr, "ws2812_sim: bad hex in: %s", line);
                    return 2;
                }
                queue_byte((uint8_t)v);
                p += 2;
            }
        } else if (!strncmp(line, "run ", 4)) {
            if (run_for(atof(line + 4)) < 0)
                return 1;
        } else if (!strncmp(line, "quit", 4)) {
            return 0;
        } else if (line[0] != '\n') {
            fprintf(stderr, "ws2812_sim: unknown command: %s", line);
            return 2;
        }
    }
    return 0;
}

static double wall_s(void)
{
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return (double)ts.tv_sec + ts.tv_nsec * 1e-9;
}

static int pty_mode(void)
{
    int slave;
    char name[256];
    struct termios raw;
    memset(&raw, 0, sizeof raw);
    cfmakeraw(&raw); /* no echo, no line editing: the bytes are a binary protocol */
    if (openpty(&pty_master, &slave, name, &raw, NULL) < 0) {
        perror("openpty");
        return 1;
    }
    /* Keep the slave open so the master never sees EIO while no client holds the port. */
    fcntl(pty_master, F_SETFL, O_NONBLOCK);
    printf("pty %s\n", name);
    fflush(stdout);
    double t0 = wall_s();
    avr_cycle_count_t c0 = avr->cycle;
    for (;;) {
        for (int i = 0; i < 200; i++)
            if (step() < 0)
                return 1;
        uint8_t buf[256];
        ssize_t n;
        while ((n = read(pty_master, buf, sizeof buf)) > 0)
            for (ssize_t i = 0; i < n; i++)
                queue_byte(buf[i]);
        struct pollfd pin = {.fd = 0, .events = POLLIN};
        if (poll(&pin, 1, 0) > 0) {
            char cmd[64];
            ssize_t got = read(0, cmd, sizeof cmd - 1);
            if (got <= 0)
                return 0; /* stdin closed: the test is done */
            cmd[got] = 0;
            if (strstr(cmd, "reset")) { /* what DTR does to a Nano when a port is opened */
                flush_leds();
                avr_reset(avr);
                last_rise = last_fall = c0 = avr->cycle; /* simavr may restart its cycle count */
                pin_high = 0;
                t0 = wall_s();
                printf("reset %.1f\n", CYC_US(avr->cycle));
                fflush(stdout);
            }
        }
        double ahead = (double)(avr->cycle - c0) / F_CPU - (wall_s() - t0);
        if (ahead > 0.001)
            usleep((useconds_t)(ahead * 1e6));
    }
    (void)slave;
}

int main(int argc, char **argv)
{
    if (argc < 2) {
        fprintf(stderr, "usage: %s FIRMWARE.elf [--pty]\n", argv[0]);
        return 2;
    }
    elf_firmware_t fw;
    memset(&fw, 0, sizeof fw);
    if (elf_read_firmware(argv[1], &fw) != 0) {
        fprintf(stderr, "ws2812_sim: cannot read %s\n", argv[1]);
        return 2;
    }
    avr = avr_make_mcu_by_name("atmega328p");
    if (!avr) {
        fprintf(stderr, "ws2812_sim: simavr lacks atmega328p\n");
        return 2;
    }
    avr_init(avr);
    avr->log = LOG_ERROR;
    fw.frequency = F_CPU;
    avr_load_firmware(avr, &fw);
    avr->frequency = F_CPU;

    uint32_t flags = 0;
    avr_ioctl(avr, AVR_IOCTL_UART_GET_FLAGS('0'), &flags);
    flags &= ~(uint32_t)(AVR_UART_FLAG_STDIO | AVR_UART_FLAG_POLL_SLEEP);
    avr_ioctl(avr, AVR_IOCTL_UART_SET_FLAGS('0'), &flags);
    uart_in = avr_io_getirq(avr, AVR_IOCTL_UART_GETIRQ('0'), UART_IRQ_INPUT);
    avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_UART_GETIRQ('0'), UART_IRQ_OUTPUT), uart_out, NULL);
    avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_UART_GETIRQ('0'), UART_IRQ_OUT_XON), uart_xon_cb, NULL);
    avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_UART_GETIRQ('0'), UART_IRQ_OUT_XOFF), uart_xoff_cb, NULL);
    avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_IOPORT_GETIRQ('D'), IOPORT_IRQ_PIN6), pin_changed, NULL);

    int rc = (argc > 2 && !strcmp(argv[2], "--pty")) ? pty_mode() : script_mode();
    flush_leds();
    avr_terminate(avr);
    return rc;
}
