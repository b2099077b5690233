//! The derain engine (being built: see issue 5).
