//! Payload decoders of `EventPacket.encoding` (formats §8).
//!
//! Each decoder is a state machine fed byte slices: [`PayloadDecoder::begin_message`] with the
//! message's fields, any number of [`PayloadDecoder::feed`] calls (a word may straddle two
//! calls), then [`PayloadDecoder::end_message`], which drops a trailing partial word. State that
//! formats §8 says persists across messages (EVT3 time base and wraps, libcaer_cmp addresses)
//! lives in the decoder, so one decoder serves one topic.

mod carry;
mod evt3;
mod libcaer;
mod libcaer_cmp;
mod mono;
mod trigger;

pub use evt3::Evt3Decoder;
pub use libcaer::LibcaerDecoder;
pub use libcaer_cmp::LibcaerCmpDecoder;
pub use mono::MonoDecoder;
pub use trigger::TriggerDecoder;

use super::error::{DecodeError, SUPPORTED_ENCODINGS};
use super::event::EventSink;

/// The fields of the message a payload belongs to.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct PacketContext {
    /// `EventPacket.time_base`, ns (ignored by EVT3, formats §8.1).
    pub time_base_ns: u64,
    pub width: u32,
    pub height: u32,
}

/// A stateful payload decoder.
pub trait PayloadDecoder {
    /// Starts a message: per-message state is reset as the encoding's rules say.
    fn begin_message(&mut self, ctx: &PacketContext);
    /// Decodes the next bytes of the current message's payload into `sink`.
    fn feed(&mut self, bytes: &[u8], sink: &mut EventSink) -> Result<(), DecodeError>;
    /// Ends the message; a trailing partial word is ignored.
    fn end_message(&mut self);
}

/// The payload encodings (formats §8).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum PayloadEncoding {
    Evt3,
    LibcaerCmp,
    Libcaer,
    Mono,
    Trigger,
}

impl PayloadEncoding {
    pub fn name(self) -> &'static str {
        match self {
            PayloadEncoding::Evt3 => "evt3",
            PayloadEncoding::LibcaerCmp => "libcaer_cmp",
            PayloadEncoding::Libcaer => "libcaer",
            PayloadEncoding::Mono => "mono",
            PayloadEncoding::Trigger => "trigger",
        }
    }
}

impl std::str::FromStr for PayloadEncoding {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        Ok(match s {
            "evt3" => PayloadEncoding::Evt3,
            "libcaer_cmp" => PayloadEncoding::LibcaerCmp,
            "libcaer" => PayloadEncoding::Libcaer,
            "mono" => PayloadEncoding::Mono,
            "trigger" => PayloadEncoding::Trigger,
            other => {
                return Err(format!(
                    "unsupported payload encoding {other:?}; supported: {SUPPORTED_ENCODINGS}"
                ))
            }
        })
    }
}

impl std::fmt::Display for PayloadEncoding {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// One decoder of any encoding (static dispatch).
#[derive(Debug, Clone)]
pub enum PayloadCodec {
    Evt3(Evt3Decoder),
    LibcaerCmp(LibcaerCmpDecoder),
    Libcaer(LibcaerDecoder),
    Mono(MonoDecoder),
    Trigger(TriggerDecoder),
}

impl PayloadCodec {
    pub fn new(encoding: PayloadEncoding) -> Self {
        match encoding {
            PayloadEncoding::Evt3 => PayloadCodec::Evt3(Evt3Decoder::default()),
            PayloadEncoding::LibcaerCmp => PayloadCodec::LibcaerCmp(LibcaerCmpDecoder::default()),
            PayloadEncoding::Libcaer => PayloadCodec::Libcaer(LibcaerDecoder::default()),
            PayloadEncoding::Mono => PayloadCodec::Mono(MonoDecoder::default()),
            PayloadEncoding::Trigger => PayloadCodec::Trigger(TriggerDecoder::default()),
        }
    }

    pub fn encoding(&self) -> PayloadEncoding {
        match self {
            PayloadCodec::Evt3(_) => PayloadEncoding::Evt3,
            PayloadCodec::LibcaerCmp(_) => PayloadEncoding::LibcaerCmp,
            PayloadCodec::Libcaer(_) => PayloadEncoding::Libcaer,
            PayloadCodec::Mono(_) => PayloadEncoding::Mono,
            PayloadCodec::Trigger(_) => PayloadEncoding::Trigger,
        }
    }

    fn inner(&mut self) -> &mut dyn PayloadDecoder {
        match self {
            PayloadCodec::Evt3(d) => d,
            PayloadCodec::LibcaerCmp(d) => d,
            PayloadCodec::Libcaer(d) => d,
            PayloadCodec::Mono(d) => d,
            PayloadCodec::Trigger(d) => d,
        }
    }

    /// Decodes one whole message payload.
    pub fn decode_message(
        &mut self,
        ctx: &PacketContext,
        payload: &[u8],
        sink: &mut EventSink,
    ) -> Result<(), DecodeError> {
        let d = self.inner();
        d.begin_message(ctx);
        let res = d.feed(payload, sink);
        d.end_message();
        res
    }
}

impl PayloadDecoder for PayloadCodec {
    fn begin_message(&mut self, ctx: &PacketContext) {
        self.inner().begin_message(ctx)
    }
    fn feed(&mut self, bytes: &[u8], sink: &mut EventSink) -> Result<(), DecodeError> {
        self.inner().feed(bytes, sink)
    }
    fn end_message(&mut self) {
        self.inner().end_message()
    }
}

/// `floor(time_base_ns / 1000)`: adding a whole number of µs to `time_base` and flooring equals
/// flooring `time_base` and adding the µs, so decoders work in µs from here on.
pub(crate) fn base_us(time_base_ns: u64) -> i64 {
    (time_base_ns / 1000) as i64
}
