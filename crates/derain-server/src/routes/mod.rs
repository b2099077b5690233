//! The handlers, one file per endpoint group.

pub mod derain;
pub mod ops;
pub mod page;
pub mod stream;
