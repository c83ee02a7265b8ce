//! A real PTP camera on USB, for a lab that has one: `#[ignore]`d, run by hand (README,
//! "PTP hardware test"). It lists the still-image devices, opens the one whose serial is
//! `PAINTDOME_USB_SERIAL` (or the first), reads DeviceInfo, storages, ISO and the vendor
//! flash-quantity property, and, when `PAINTDOME_USB_CAPTURE=1`, takes one picture,
//! downloads it and deletes it from the card.

use std::time::Instant;

use paintdome::dome::ptp::backend::ExposureControls;
use paintdome::dome::ptp::client::{ClientConfig, PtpClient};
use paintdome::dome::ptp::codec::{DataType, PropertyCode};
use paintdome::dome::ptp::usb::{UsbConfig, UsbTransport, list_cameras};
use paintdome::rig::VendorProfile;

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
#[ignore = "needs a PTP camera on USB"]
async fn real_usb_camera_session() {
    let cameras = tokio::task::spawn_blocking(list_cameras).await.unwrap().unwrap();
    for c in &cameras {
        eprintln!(
            "bus {} address {} port {:?}: {:04x}:{:04x} serial {:?}, interface {:?}",
            c.bus, c.address, c.port_path, c.vendor_id, c.product_id, c.serial, c.interface
        );
    }
    let wanted = std::env::var("PAINTDOME_USB_SERIAL").ok();
    let camera = cameras
        .into_iter()
        .find(|c| wanted.is_none() || c.serial == wanted)
        .expect("a still-image (6/1/1) device with the wanted serial");
    let transport = tokio::task::spawn_blocking(move || UsbTransport::open(&camera, UsbConfig::default()))
        .await
        .unwrap()
        .expect("claims the interface");
    let mut client = PtpClient::open(transport, ClientConfig::default())
        .await
        .expect("OpenSession and GetDeviceInfo");
    let info = client.device_info().unwrap().clone();
    eprintln!(
        "{} {} {} (vendor extension {:#x} {:?}), {} operations, {} properties",
        info.manufacturer,
        info.model,
        info.serial_number,
        info.vendor_extension_id,
        info.vendor_extension_desc,
        info.operations_supported.len(),
        info.device_properties_supported.len()
    );
    for storage in client.storage_ids().await.unwrap() {
        let s = client.storage_info(storage).await.unwrap();
        eprintln!("storage {:#x}: {s:?}", storage.0);
    }
    if info
        .device_properties_supported
        .contains(&PropertyCode::EXPOSURE_INDEX)
    {
        let iso = client
            .device_prop_desc(PropertyCode::EXPOSURE_INDEX)
            .await
            .unwrap();
        eprintln!("ExposureIndex: {iso:?}");
    }
    for profile in [VendorProfile::CanonPowershot, VendorProfile::Nikon] {
        let Some(fq) = ExposureControls::for_profile(profile).flash_quantity else {
            continue;
        };
        if info.device_properties_supported.contains(&fq.property) {
            let desc = client.device_prop_desc(fq.property).await.unwrap();
            eprintln!("{profile} flash quantity {}: {desc:?}", fq.property);
        }
    }
    if std::env::var_os("PAINTDOME_USB_CAPTURE").is_some() {
        let t = Instant::now();
        let capture = client
            .capture()
            .await
            .expect("InitiateCapture, ObjectAdded, CaptureComplete");
        let object = capture.objects[0];
        let info = client.object_info(object).await.unwrap();
        let bytes = client.get_object(object).await.unwrap();
        assert_eq!(bytes.len() as u64, u64::from(info.compressed_size));
        eprintln!(
            "captured {} ({} bytes) in {:.2} s",
            info.filename,
            bytes.len(),
            t.elapsed().as_secs_f64()
        );
        client.delete_object(object).await.unwrap();
    }
    let value = client
        .device_prop_value(PropertyCode::EXPOSURE_INDEX, DataType::UInt16)
        .await;
    eprintln!("ExposureIndex now {value:?}");
    client.close().await.unwrap();
}
