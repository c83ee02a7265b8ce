//! PTP integration tests: the codec, the session client over USB, PTP/IP and the in-memory
//! loopback, the PTP dome and backend selection.
//!
//! One test binary, kept apart from `tests/pipeline`: these tests run sub-second transport
//! timeouts, so they do not share the process with the numeric tests that keep both cores
//! busy. Each integration-test binary links the whole crate, so there are only two.

mod backend;
mod codec;
mod dome;
mod ip;
mod usb;
