/* LMUAV LED controller: ATmega328P (Arduino Nano) at 16 MHz, WS2812 chain of 19 LEDs on PD6 (Arduino D6),
 * framed protocol on the hardware UART at 115200 8N1 (see protocol.h and schemas/led_link.py). */
#include <avr/interrupt.h>
#include <avr/io.h>
#include <avr/wdt.h>
#include <util/atomic.h>

#include "protocol.h"

#define WS2812_DDR DDRD
#define WS2812_PORT PORTD
#define WS2812_BIT PD6
#define RX_SIZE 64 /* power of two */

static volatile uint8_t rx_buf[RX_SIZE];
static volatile uint8_t rx_head, rx_tail;
static volatile uint32_t ms_ticks;

/* The watchdog stays on across its own reset; turn it off before anything can hang. */
void wdt_init(void) __attribute__((naked, used, section(".init3")));
void wdt_init(void)
{
    MCUSR = 0;
    wdt_disable();
}

ISR(USART_RX_vect)
{
    uint8_t byte = UDR0;
    uint8_t next = (uint8_t)((rx_head + 1) & (RX_SIZE - 1));
    if (next != rx_tail) { /* full: drop; the frame's CRC then fails and the host resends */
        rx_buf[rx_head] = byte;
        rx_head = next;
    }
}

ISR(TIMER0_COMPA_vect) { ms_ticks++; }

static uint32_t millis(void)
{
    uint32_t t;
    ATOMIC_BLOCK(ATOMIC_RESTORESTATE) { t = ms_ticks; }
    return t;
}

static void uart_init(void)
{
    UCSR0A = _BV(U2X0);
    UBRR0 = 16; /* 16 MHz / (8 * 17) = 117647 baud, +2.1 % from 115200 */
    UCSR0B = _BV(RXEN0) | _BV(TXEN0) | _BV(RXCIE0);
    UCSR0C = _BV(UCSZ01) | _BV(UCSZ00);
}

static void uart_write(const uint8_t *data, uint8_t n)
{
    while (n--) {
        while (!(UCSR0A & _BV(UDRE0)))
            ;
        UDR0 = *data++;
    }
}

static void timer_init(void)
{
    TCCR0A = _BV(WGM01);              /* CTC */
    TCCR0B = _BV(CS01) | _BV(CS00);   /* /64 */
    OCR0A = 249;                      /* 16 MHz / 64 / 250 = 1 kHz */
    TIMSK0 = _BV(OCIE0A);
}

/* 20 cycles (1.25 us) per bit: a 0 is high 6 cycles (375 ns), a 1 is high 12 cycles (750 ns). */
static void ws2812_send(const uint8_t *grb, uint8_t n)
{
    uint8_t hi = WS2812_PORT | _BV(WS2812_BIT);
    uint8_t lo = WS2812_PORT & (uint8_t)~_BV(WS2812_BIT);
    ATOMIC_BLOCK(ATOMIC_RESTORESTATE)
    {
        while (n--) {
            uint8_t byte = *grb++, bits = 8;
            __asm__ volatile(
                "1:  out %[port], %[hi]  \n\t"
                "    nop \n\t nop \n\t nop \n\t nop \n\t"
                "    sbrs %[byte], 7     \n\t"
                "    out %[port], %[lo]  \n\t"
                "    lsl %[byte]         \n\t"
                "    nop \n\t nop \n\t nop \n\t nop \n\t"
                "    out %[port], %[lo]  \n\t"
                "    nop \n\t nop \n\t nop \n\t nop \n\t"
                "    dec %[bits]         \n\t"
                "    brne 1b             \n\t"
                : [byte] "+r"(byte), [bits] "+r"(bits)
                : [port] "I"(_SFR_IO_ADDR(WS2812_PORT)), [hi] "r"(hi), [lo] "r"(lo));
        }
    }
}

static link_device_t dev;
static uint8_t grb[3 * LINK_N_LEDS];
static uint8_t reply[LINK_MAX_FRAME];

static void show_if_needed(void)
{
    if (!dev.refresh)
        return;
    link_device_render(&dev, grb);
    ws2812_send(grb, sizeof grb);
    dev.refresh = 0;
}

int main(void)
{
    WS2812_DDR |= _BV(WS2812_BIT);
    WS2812_PORT &= (uint8_t)~_BV(WS2812_BIT);
    uart_init();
    timer_init();
    wdt_enable(WDTO_250MS);
    sei();
    link_device_init(&dev, millis());
    show_if_needed();
    uart_write(reply, link_device_hello(&dev, millis(), reply));
    for (;;) {
        wdt_reset();
        uint32_t now = millis();
        while (rx_tail != rx_head) {
            uint8_t byte = rx_buf[rx_tail];
            rx_tail = (uint8_t)((rx_tail + 1) & (RX_SIZE - 1));
            uint8_t n = link_device_rx(&dev, byte, now, reply);
            show_if_needed(); /* LEDs first, then the ack: the host sends nothing while interrupts are off */
            if (n)
                uart_write(reply, n);
        }
        link_device_tick(&dev, now);
        show_if_needed();
    }
}
