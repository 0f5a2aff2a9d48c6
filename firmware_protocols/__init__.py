"""Wire-level protocol definitions and the device emulators that speak them."""
