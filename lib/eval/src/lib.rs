//! defgrasp-eval (under construction).
