//! The session client's response parsing: a client over an in-memory transport whose
//! device side is the fuzzer's bytes, split into USB-style containers. Every operation
//! must end in a value or a typed error, never a panic or a hang.
#![no_main]

use std::collections::VecDeque;
use std::time::Duration;

use libfuzzer_sys::fuzz_target;
use paintdome::dome::ptp::client::{BusyRetry, ClientConfig, PtpClient, SessionId, Timeouts};
use paintdome::dome::ptp::codec::{
    Command, Container, DataType, DeviceStatus, Event, ObjectHandle, OperationCode, PropertyCode,
    ResponseCode, StorageId, TransactionId,
};
use paintdome::dome::ptp::transport::{DataDirection, DataPhase, Incoming, PtpTransport, TransportError};

/// Device-to-host containers cut from the input: each a u16 length, then that many bytes.
struct FuzzedDevice {
    frames: VecDeque<Vec<u8>>,
    /// The payload of the data phase being read, in chunks.
    data: VecDeque<Vec<u8>>,
}

impl FuzzedDevice {
    fn new(mut input: &[u8]) -> FuzzedDevice {
        let mut frames = VecDeque::new();
        while let Some((len, rest)) = input.split_at_checked(2) {
            let n = usize::from(u16::from_le_bytes([len[0], len[1]])).min(rest.len());
            let (frame, rest) = rest.split_at(n);
            frames.push_back(frame.to_vec());
            input = rest;
        }
        FuzzedDevice {
            frames,
            data: VecDeque::new(),
        }
    }
}

impl PtpTransport for FuzzedDevice {
    async fn send_command(
        &mut self,
        _: &Command,
        _: DataDirection,
        _: Duration,
    ) -> Result<(), TransportError> {
        Ok(())
    }

    async fn send_data(
        &mut self,
        _: OperationCode,
        _: TransactionId,
        _: &[u8],
        _: Duration,
    ) -> Result<(), TransportError> {
        Ok(())
    }

    async fn receive(&mut self, _: Duration) -> Result<Incoming, TransportError> {
        let frame = self.frames.pop_front().ok_or(TransportError::Timeout)?;
        match Container::decode(&frame)? {
            Container::Data(d) => {
                let payload_len = Some(d.payload.len() as u64);
                // Chunks of uneven size, as a transport hands them out.
                self.data = d.payload.chunks(7).map(<[u8]>::to_vec).collect();
                Ok(Incoming::Data(DataPhase {
                    code: d.code,
                    transaction: d.transaction,
                    payload_len,
                }))
            }
            Container::Response(r) => Ok(Incoming::Response(r)),
            other => Err(TransportError::Protocol(format!(
                "{:?} container from the device",
                other.kind()
            ))),
        }
    }

    async fn receive_data(&mut self, _: Duration) -> Result<Option<Vec<u8>>, TransportError> {
        Ok(self.data.pop_front())
    }

    async fn receive_event(&mut self, _: Duration) -> Result<Event, TransportError> {
        let frame = self.frames.pop_front().ok_or(TransportError::Timeout)?;
        Ok(Event::decode(&frame)?)
    }

    async fn drain(&mut self, _: Duration) -> Result<usize, TransportError> {
        Ok(self.data.drain(..).map(|c| c.len()).sum())
    }

    async fn cancel(&mut self, _: TransactionId, _: Duration) -> Result<(), TransportError> {
        Ok(())
    }

    async fn reset(&mut self, _: Duration) -> Result<(), TransportError> {
        Ok(())
    }

    async fn status(&mut self, _: Duration) -> Result<DeviceStatus, TransportError> {
        Ok(DeviceStatus {
            code: ResponseCode::OK,
            params: Vec::new(),
        })
    }
}

fn config() -> ClientConfig {
    let t = Duration::from_millis(5);
    ClientConfig {
        session: SessionId::FIRST,
        timeouts: Timeouts {
            command: t,
            data: t,
            capture: t,
            recovery: t,
        },
        busy: BusyRetry {
            attempts: 2,
            first_delay: Duration::ZERO,
            max_delay: Duration::ZERO,
        },
    }
}

fuzz_target!(|data: &[u8]| {
    let runtime = tokio::runtime::Builder::new_current_thread()
        .enable_time()
        .start_paused(true)
        .build()
        .unwrap();
    runtime.block_on(async {
        let mut client = PtpClient::new(FuzzedDevice::new(data), config());
        let _ = client.connect().await;
        let _ = client.get_device_info().await;
        let _ = client.storage_ids().await;
        let _ = client.storage_info(StorageId(0x0001_0001)).await;
        let _ = client.object_handles(StorageId(0xFFFF_FFFF), None).await;
        let _ = client.object_info(ObjectHandle(1)).await;
        let _ = client.get_object(ObjectHandle(1)).await;
        let _ = client.device_prop_desc(PropertyCode::EXPOSURE_INDEX).await;
        let _ = client
            .device_prop_value(PropertyCode::EXPOSURE_INDEX, DataType::UInt16)
            .await;
        let _ = client.capture().await;
        let _ = client.close().await;
    });
});
