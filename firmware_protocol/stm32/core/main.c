/* main.c - the main loop, shared by every board: drain the link, run the 1 kHz tick (as many ticks as the
 * board says are due: 0 or 1 with a periodic SysTick, the ms elapsed on a board that sleeps between events),
 * feed the watchdog only from a healthy loop, sleep until the next interrupt or the core's next event. */
#include "app.h"
#include "board.h"

static app_t app;

int main(void)
{
    if (board_init() != 0) {
        for (;;) board_idle(0u); /* no clock: pins stay inputs, the drivers' enable stays pulled low */
    }
    app_init(&app, board_micros());
    for (;;) {
        uint8_t b;
        int n;
        while (board_link_getc(&b)) app_rx_byte(&app, b, board_micros());
        board_poll();
        app_poll(&app, board_micros());
        for (n = board_take_tick(); n > 0; n--) {
            uint32_t now = board_micros();
            app_tick(&app, now);
            if (app_healthy(&app, board_micros())) board_feed_watchdog();
        }
        board_idle(app_next_event_us(&app, board_micros()));
    }
}
