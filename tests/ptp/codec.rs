//! PTP datasets decoded from byte fixtures assembled field by field in the order of
//! libgphoto2 `ptp-pack.c` (`ptp_unpack_DI`, `ptp_unpack_OI`, `ptp_unpack_SI`), independent of
//! the crate's encoder, so a field-order mistake made the same way in both directions is still
//! caught. Then one session end to end through the public API.

use paintdome::dome::ptp::client::{ClientConfig, PtpClient};
use paintdome::dome::ptp::codec::{
    Container, DeviceInfo, EventCode, ObjectFormat, ObjectHandle, ObjectInfo, OperationCode, PropertyCode,
    StorageId, StorageInfo,
};
use paintdome::dome::ptp::loopback::{LoopbackConfig, LoopbackTransport};
use paintdome::dome::ptp::responder::{CameraResponder, CameraSpec, image_bytes};

/// Little-endian fixture builder.
#[derive(Default)]
struct Bytes(Vec<u8>);

impl Bytes {
    fn u8(mut self, v: u8) -> Bytes {
        self.0.push(v);
        self
    }
    fn u16(mut self, v: u16) -> Bytes {
        self.0.extend_from_slice(&v.to_le_bytes());
        self
    }
    fn u32(mut self, v: u32) -> Bytes {
        self.0.extend_from_slice(&v.to_le_bytes());
        self
    }
    fn u64(mut self, v: u64) -> Bytes {
        self.0.extend_from_slice(&v.to_le_bytes());
        self
    }
    /// ASCII text as a PTP string: count with NUL, UCS-2LE, NUL.
    fn str(mut self, s: &str) -> Bytes {
        self.0.push(s.len() as u8 + 1);
        for b in s.bytes() {
            self.0.extend_from_slice(&[b, 0]);
        }
        self.0.extend_from_slice(&[0, 0]);
        self
    }
    fn u16s(self, values: &[u16]) -> Bytes {
        values
            .iter()
            .fold(self.u32(values.len() as u32), |b, &v| b.u16(v))
    }
}

#[test]
fn device_info_fixture() {
    let bytes = Bytes::default()
        .u16(100) // StandardVersion
        .u32(6) // VendorExtensionID
        .u16(110) // VendorExtensionVersion
        .str("microsoft.com: 1.0") // VendorExtensionDesc
        .u16(0) // FunctionalMode
        .u16s(&[0x1001, 0x1002, 0x100E]) // OperationsSupported
        .u16s(&[0x4002, 0x400D]) // EventsSupported
        .u16s(&[0x500C, 0x500F]) // DevicePropertiesSupported
        .u16s(&[0x3801]) // CaptureFormats
        .u16s(&[0x3801, 0x3000]) // ImageFormats
        .str("Maker") // Manufacturer
        .str("Model 9") // Model
        .str("1.2.3") // DeviceVersion
        .str("0042"); // SerialNumber
    let di = DeviceInfo::decode(&bytes.0).unwrap();
    assert_eq!(di.standard_version, 100);
    assert_eq!(di.vendor_extension_id, 6);
    assert_eq!(di.vendor_extension_version, 110);
    assert_eq!(di.vendor_extension_desc, "microsoft.com: 1.0");
    assert_eq!(
        di.operations_supported,
        [
            OperationCode::GET_DEVICE_INFO,
            OperationCode::OPEN_SESSION,
            OperationCode::INITIATE_CAPTURE
        ]
    );
    assert_eq!(
        di.events_supported,
        [EventCode::OBJECT_ADDED, EventCode::CAPTURE_COMPLETE]
    );
    assert_eq!(
        di.device_properties_supported,
        [PropertyCode::FLASH_MODE, PropertyCode::EXPOSURE_INDEX]
    );
    assert_eq!(di.capture_formats, [ObjectFormat::EXIF_JPEG]);
    assert_eq!(
        di.image_formats,
        [ObjectFormat::EXIF_JPEG, ObjectFormat::UNDEFINED]
    );
    assert_eq!(
        [
            di.manufacturer.as_str(),
            &di.model,
            &di.device_version,
            &di.serial_number
        ],
        ["Maker", "Model 9", "1.2.3", "0042"]
    );
    assert_eq!(di.encode().unwrap(), bytes.0, "and back to the same bytes");
}

#[test]
fn object_info_fixture() {
    let bytes = Bytes::default()
        .u32(0x0001_0001) // StorageID
        .u16(0x3801) // ObjectFormat
        .u16(1) // ProtectionStatus
        .u32(2_500_000) // ObjectCompressedSize
        .u16(0x3808) // ThumbFormat (JFIF)
        .u32(5_000) // ThumbCompressedSize
        .u32(160) // ThumbPixWidth
        .u32(120) // ThumbPixHeight
        .u32(3264) // ImagePixWidth
        .u32(2448) // ImagePixHeight
        .u32(24) // ImageBitDepth
        .u32(0x10) // ParentObject
        .u16(0) // AssociationType
        .u32(0) // AssociationDesc
        .u32(3) // SequenceNumber
        .str("IMG_0042.JPG") // Filename
        .str("20090102T030405") // CaptureDate
        .str("20090102T030406") // ModificationDate
        .str(""); // Keywords
    let oi = ObjectInfo::decode(&bytes.0).unwrap();
    assert_eq!(oi.storage_id, StorageId(0x0001_0001));
    assert_eq!(oi.object_format, ObjectFormat::EXIF_JPEG);
    assert_eq!(oi.protection_status, 1);
    assert_eq!(oi.compressed_size, 2_500_000);
    assert_eq!(oi.thumb_format, ObjectFormat(0x3808));
    assert_eq!(oi.thumb_compressed_size, 5_000);
    assert_eq!((oi.thumb_pix_width, oi.thumb_pix_height), (160, 120));
    assert_eq!(
        (oi.image_pix_width, oi.image_pix_height, oi.image_bit_depth),
        (3264, 2448, 24)
    );
    assert_eq!(oi.parent_object, ObjectHandle(0x10));
    assert_eq!(oi.sequence_number, 3);
    assert_eq!(oi.filename, "IMG_0042.JPG");
    assert_eq!(oi.capture_date, "20090102T030405");
    assert_eq!(oi.modification_date, "20090102T030406");
    assert_eq!(oi.keywords, "");
}

#[test]
fn storage_info_fixture() {
    let bytes = Bytes::default()
        .u16(4) // StorageType
        .u16(2) // FilesystemType
        .u16(1) // AccessCapability
        .u64(8_000_000_000) // MaxCapability
        .u64(7_000_000_000) // FreeSpaceInBytes
        .u32(1234) // FreeSpaceInImages
        .str("SD") // StorageDescription
        .str("CANON"); // VolumeLabel
    let si = StorageInfo::decode(&bytes.0).unwrap();
    assert_eq!(
        (si.storage_type, si.filesystem_type, si.access_capability),
        (4, 2, 1)
    );
    assert_eq!(
        (si.max_capacity, si.free_space_bytes),
        (8_000_000_000, 7_000_000_000)
    );
    assert_eq!(si.free_space_images, 1234);
    assert_eq!(
        (si.description.as_str(), si.volume_label.as_str()),
        ("SD", "CANON")
    );
}

#[test]
fn get_device_info_reply_as_captured_off_the_wire() {
    // A data container then a response, as two bulk-IN transfers of one transaction.
    let payload = Bytes::default().u16(100).u32(0).u16(0).u8(0).u16(0);
    let payload = ["", "", "", "", ""].iter().fold(payload, |b, _| b.u32(0));
    let payload = ["A", "B", "C", "D"].iter().fold(payload, |b, s| b.str(s)).0;
    let data = Bytes::default()
        .u32(12 + payload.len() as u32)
        .u16(2)
        .u16(0x1001)
        .u32(1);
    let mut data = data.0;
    data.extend_from_slice(&payload);
    let Container::Data(d) = Container::decode(&data).unwrap() else {
        panic!("a data container");
    };
    assert_eq!((d.code, d.transaction.0), (OperationCode::GET_DEVICE_INFO, 1));
    assert_eq!(DeviceInfo::decode(&d.payload).unwrap().model, "B");
    let response = Bytes::default().u32(12).u16(3).u16(0x2001).u32(1).0;
    assert!(matches!(Container::decode(&response).unwrap(), Container::Response(r) if r.transaction.0 == 1));
}

#[tokio::test]
async fn capture_and_download_through_the_public_api() {
    let spec = CameraSpec {
        image_len: 50_000,
        ..CameraSpec::default()
    };
    let transport = LoopbackTransport::new(CameraResponder::new(spec), LoopbackConfig::default());
    let mut client = PtpClient::open(transport, ClientConfig::default()).await.unwrap();
    let capture = client.capture().await.unwrap();
    let handle = capture.objects[0];
    assert_eq!(
        client.get_object(handle).await.unwrap(),
        image_bytes(handle, 50_000)
    );
    client.delete_object(handle).await.unwrap();
    assert!(
        client
            .object_handles(StorageId::ALL, None)
            .await
            .unwrap()
            .is_empty()
    );
    client.close().await.unwrap();
}
