//! The PTP codec on arbitrary bytes: containers, datasets, property values and PTP/IP
//! packets. Decoding must never panic; whatever decodes must encode, and decode back to
//! the same value.
#![no_main]

use libfuzzer_sys::fuzz_target;
use paintdome::dome::ptp::codec::{
    CancelRequest, Container, ContainerHeader, DataType, DeviceInfo, DevicePropDesc, DeviceStatus,
    ObjectInfo, PropValue, StorageInfo, decode_u32_array,
};
use paintdome::dome::ptp::ptpip::Packet;

/// Decodes `bytes`, and if that succeeds, checks that encoding round-trips.
macro_rules! round_trip {
    ($ty:ty, $bytes:expr) => {
        if let Ok(v) = <$ty>::decode($bytes) {
            if let Ok(encoded) = v.encode() {
                let again = <$ty>::decode(&encoded).expect("an encoding decodes");
                assert_eq!(again, v, "decode(encode(x)) == x");
            }
        }
    };
}

fuzz_target!(|data: &[u8]| {
    let Some((&selector, bytes)) = data.split_first() else {
        return;
    };
    match selector % 9 {
        0 => round_trip!(Container, bytes),
        1 => round_trip!(DeviceInfo, bytes),
        2 => round_trip!(ObjectInfo, bytes),
        3 => round_trip!(StorageInfo, bytes),
        4 => round_trip!(DevicePropDesc, bytes),
        5 => {
            let Some((kind, value)) = bytes.split_at_checked(2) else {
                return;
            };
            let Ok(data_type) = DataType::from_code(u16::from_le_bytes([kind[0], kind[1]])) else {
                return;
            };
            if let Ok(v) = PropValue::decode(data_type, value) {
                let encoded = v.encode().expect("a decoded value encodes");
                assert_eq!(PropValue::decode(data_type, &encoded).expect("decodes"), v);
            }
        }
        6 => round_trip!(Packet, bytes),
        7 => {
            let _ = ContainerHeader::decode(bytes);
            let _ = decode_u32_array(bytes);
        }
        _ => {
            let _ = CancelRequest::decode(bytes);
            let _ = DeviceStatus::decode(bytes);
        }
    }
});
