use std::io::{self, Write};

use mavlink::dialects::ardupilotmega::MavMessage;
use mavlink::{MavHeader, MavlinkVersion};

use super::Frame;

/// Writes tlog records: 8-byte big-endian UNIX µs, then the raw packet.
pub struct TlogWriter<W: Write> {
    out: W,
    records: u64,
}

impl<W: Write> TlogWriter<W> {
    pub fn new(out: W) -> Self {
        TlogWriter { out, records: 0 }
    }

    /// # Errors
    /// The underlying writer failed.
    pub fn write_frame(&mut self, time_usec: u64, frame: &Frame) -> io::Result<()> {
        self.out.write_all(&time_usec.to_be_bytes())?;
        self.out.write_all(frame.as_bytes())?;
        self.records += 1;
        Ok(())
    }

    /// Encodes `msg` and writes it as one record.
    ///
    /// # Errors
    /// The underlying writer failed.
    pub fn write_message(
        &mut self,
        time_usec: u64,
        version: MavlinkVersion,
        header: MavHeader,
        msg: &MavMessage,
    ) -> io::Result<()> {
        self.write_frame(time_usec, &Frame::encode(version, header, msg))
    }

    pub fn records(&self) -> u64 {
        self.records
    }

    /// Flushes and returns the inner writer.
    ///
    /// # Errors
    /// The final flush failed.
    pub fn finish(mut self) -> io::Result<W> {
        self.out.flush()?;
        Ok(self.out)
    }
}
