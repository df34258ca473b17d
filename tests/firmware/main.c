/*
 * A control loop as firmware would write it: it includes the exported
 * header and calls cbc_control, and nothing in it names a controller, so
 * it compiles unchanged against every export of every redeploy.
 *
 * It reads states (CBC_CONTROL_X_DIM binary doubles each) on stdin and
 * writes, per state, the return code (an int) and u (CBC_CONTROL_U_DIM
 * doubles) on stdout. u is filled with a marker before each call, so that
 * a call that refuses its state shows that it left u untouched.
 */
#include <stdio.h>
#include <string.h>

#include "cbc_control.h"

int main(void)
{
    double x[CBC_CONTROL_X_DIM], u[CBC_CONTROL_U_DIM];
    const double untouched = -12345.0;
    int i, code;

    while (fread(x, sizeof x[0], CBC_CONTROL_X_DIM, stdin) == CBC_CONTROL_X_DIM) {
        for (i = 0; i < CBC_CONTROL_U_DIM; i++)
            u[i] = untouched;
        code = cbc_control(x, u);
        if (code != CBC_CONTROL_OK) {
            for (i = 0; i < CBC_CONTROL_U_DIM; i++)
                if (memcmp(&u[i], &untouched, sizeof u[i]) != 0)
                    return 3; /* a refused state must leave u as it was */
            if (code != CBC_CONTROL_OUTSIDE_X && code != CBC_CONTROL_NOT_FINITE)
                return 4;
        }
        if (fwrite(&code, sizeof code, 1, stdout) != 1
            || fwrite(u, sizeof u[0], CBC_CONTROL_U_DIM, stdout) != CBC_CONTROL_U_DIM)
            return 1;
    }
    /* The set the certificate holds on, as the firmware sees it. */
    for (i = 0; i < CBC_CONTROL_X_DIM; i++)
        fprintf(stderr, "x%d in [%a, %a]\n", i + 1, cbc_control_x_lower[i], cbc_control_x_upper[i]);
    return 0;
}
