/* One line per status code, for logs and the CLI. */
#include "pwfsrec.h"

const char *pwfsrec_status_string(pwfsrec_status st)
{
    switch (st) {
    case PWFSREC_OK: return "ok";
    case PWFSREC_E_NULL: return "a required pointer is NULL";
    case PWFSREC_E_NOT_INIT: return "context is not initialised (call init first)";
    case PWFSREC_E_MODEL: return "context was initialised for another model, or the model descriptor is invalid";
    case PWFSREC_E_CTX_SIZE: return "context storage is smaller than this model needs";
    case PWFSREC_E_ARG: return "an argument or option is out of range";
    case PWFSREC_E_PATH: return "this model was generated without that path (no calibration given; slopes_gc and hybrid also need the manifest's linear_base, hybrid a residual network)";
    case PWFSREC_E_CPU: return "the requested kernel set needs an instruction set this CPU lacks (AVX2, AVX-512 or AVX512_BF16)";
    case PWFSREC_E_THREAD: return "the worker thread could not be started (a library without the POSIX layer has none: set start_worker = 0)";
    case PWFSREC_E_FPENV: return "floating-point environment is not round-to-nearest without FTZ/DAZ";
    case PWFSREC_E_SATURATED: return "frame has a saturated pixel";
    case PWFSREC_E_NO_FLUX: return "frame has no flux (total is zero, negative or not finite)";
    case PWFSREC_E_NONFINITE_INPUT: return "frame holds NaN or Inf";
    case PWFSREC_E_NONFINITE_OUTPUT: return "a mode came out NaN or Inf; outputs not written";
    case PWFSREC_E_INTERNAL: return "internal error: the two parts disagreed";
    }
    return "unknown status";
}
