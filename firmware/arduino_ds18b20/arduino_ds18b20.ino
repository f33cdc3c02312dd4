/*
 * DS18B20 thermometer for the FTM115 thermal-drift compensation (teleopd, docs/thermometer.md).
 *
 * Reads one DS18B20 glued to the base of the force-torque sensor and sends one line every 10 ms
 * (100 Hz, as in thesis §3.5) at 115200 baud, 8N1:
 *
 *     $T,<seq>,<raw16>,<status>*<CC>\n          e.g.  $T,42,389,0*54
 *
 *   seq     decimal u16 line counter, wraps 65535 -> 0, restarts at 0 after a reset
 *   raw16   decimal int16 temperature register, sixteenths of a degree C (0.0625 C at 12 bit);
 *           integers keep float formatting off the AVR and the value exact
 *   status  0 OK           a conversion finished since the previous line (new value)
 *           1 REPEAT       still converting: the previous conversion's value, resent
 *           2 POWER_ON     the register holds 85.0 C (0x0550) without a confirmed conversion
 *           3 DISCONNECTED no device / all-zero scratchpad (DallasTemperature's -127 C)
 *           4 BUS_CRC      scratchpad CRC-8 mismatch on the 1-wire bus
 *           5 TIMEOUT      no conversion result within 2 x the conversion time
 *   CC      CRC-8 Dallas/Maxim (OneWire::crc8, poly x^8+x^5+x^4+1) over the bytes between '$'
 *           and '*', two upper-case hex digits
 *
 * After reset (opening the port toggles DTR and resets most boards) the sketch sends
 *     $H,<firmware>,<resolution_bits>,<n_sensors>*<CC>\n
 * and then stays quiet until the first conversion is done (750 ms at 12 bit).
 *
 * Never blocks: setWaitForConversion(false) makes requestTemperatures() return at once; the
 * result is collected by millis() after millisToWaitForConversion(); a line is skipped (its seq
 * still used, so the host sees the gap) when the serial TX buffer has no room for it.
 *
 * Wiring: DS18B20 DQ to pin 2 with a 4.7 kOhm pull-up to 5 V, VDD to 5 V (external power: the
 * sensor can then report "conversion done" and a stuck conversion becomes TIMEOUT; in parasite
 * mode the sketch waits the full conversion time).
 * Libraries: OneWire >= 2.3, DallasTemperature >= 3.9 (readScratchPad returning bool).
 */

#include <OneWire.h>
#include <DallasTemperature.h>

static const char FIRMWARE[] = "1.0.0";
static const uint8_t ONE_WIRE_PIN = 2;
static const uint32_t BAUD = 115200;
static const uint8_t RESOLUTION_BITS = 12;
static const uint16_t LINE_PERIOD_MS = 10;          // 100 Hz
static const int16_t RAW_POWER_ON = 0x0550;         // 85.0 C power-up register value
static const int16_t RAW_DISCONNECTED = -127 * 16;  // -127 C in sixteenths

enum Status : uint8_t {
  ST_OK = 0, ST_REPEAT = 1, ST_POWER_ON = 2, ST_DISCONNECTED = 3, ST_BUS_CRC = 4, ST_TIMEOUT = 5
};

OneWire oneWire(ONE_WIRE_PIN);
DallasTemperature sensors(&oneWire);
DeviceAddress address;
bool haveAddress = false;
bool parasite = false;

uint16_t seq = 0;
int16_t raw16 = 0;
uint8_t status = ST_OK;
bool haveValue = false;      // something to send (quiet until the first conversion)
bool fresh = false;          // the next line carries a new conversion
int16_t lastGoodRaw = 0;
bool haveGood = false;
uint16_t conversionMs = 750;
uint32_t conversionStart = 0;
uint32_t nextLine = 0;

static void sendRecord(const char *body) {
  // '$' body '*' CC '\n'; checksum is the 1-wire CRC-8 of body.
  uint8_t len = strlen(body);
  uint8_t crc = OneWire::crc8((const uint8_t *)body, len);
  if (Serial.availableForWrite() < len + 5) {
    return;                  // TX buffer full: drop this line rather than block the loop
  }
  static const char HEX_DIGITS[] = "0123456789ABCDEF";
  Serial.write('$');
  Serial.write((const uint8_t *)body, len);
  Serial.write('*');
  Serial.write(HEX_DIGITS[crc >> 4]);
  Serial.write(HEX_DIGITS[crc & 0x0F]);
  Serial.write('\n');
}

static void requestConversion() {
  if (haveAddress) {
    sensors.requestTemperaturesByAddress(address);
  } else {
    sensors.requestTemperatures();
  }
  conversionStart = millis();
}

static void findSensor() {
  sensors.begin();
  haveAddress = sensors.getAddress(address, 0);
  if (haveAddress) {
    sensors.setResolution(address, RESOLUTION_BITS);
  }
  parasite = sensors.isParasitePowerMode();
  sensors.setWaitForConversion(false);     // requestTemperatures() returns at once
  conversionMs = sensors.millisToWaitForConversion(RESOLUTION_BITS);
}

// Read the scratchpad of the finished conversion and classify it.
static void collectConversion() {
  uint8_t sp[9];
  if (!haveAddress || !sensors.readScratchPad(address, sp)) {
    raw16 = RAW_DISCONNECTED;
    status = ST_DISCONNECTED;
    findSensor();                          // re-scan: the sensor may have been re-plugged
    return;
  }
  bool allZero = true;
  for (uint8_t i = 0; i < 9; i++) {
    allZero = allZero && sp[i] == 0;
  }
  if (allZero) {
    raw16 = RAW_DISCONNECTED;
    status = ST_DISCONNECTED;
  } else if (OneWire::crc8(sp, 8) != sp[8]) {
    status = ST_BUS_CRC;                   // keep the previous raw16
  } else {
    int16_t raw = (int16_t)(((uint16_t)sp[1] << 8) | sp[0]);
    // 85.0 C right after power-up (or a brown-out) means "no conversion yet"; it is real only
    // when the previous good value was already close to it.
    bool near85 = haveGood && abs(lastGoodRaw - RAW_POWER_ON) <= 32;   // within 2 C
    raw16 = raw;
    if (raw == RAW_POWER_ON && !near85) {
      status = ST_POWER_ON;
    } else {
      status = ST_OK;
      lastGoodRaw = raw;
      haveGood = true;
    }
  }
}

void setup() {
  Serial.begin(BAUD);
  findSensor();
  char body[32];
  snprintf(body, sizeof(body), "H,%s,%u,%u", FIRMWARE, (unsigned)RESOLUTION_BITS,
           (unsigned)sensors.getDeviceCount());
  sendRecord(body);
  requestConversion();
  nextLine = millis();
}

void loop() {
  uint32_t now = millis();
  uint32_t elapsed = now - conversionStart;          // unsigned: safe across millis() wrap
  if (elapsed >= conversionMs) {
    // After the datasheet's maximum time the result must be there.  With external power the
    // sensor says so (a read time slot returns 1, ~70 us); in parasite mode it cannot answer and
    // the full wait is all there is.
    bool done = parasite || sensors.isConversionComplete();
    if (done) {
      collectConversion();
      haveValue = true;
      fresh = true;
      requestConversion();
    } else if (elapsed >= 2u * conversionMs) {
      status = ST_TIMEOUT;                           // keep raw16; the host will not use it
      haveValue = true;
      fresh = true;
      requestConversion();
    }
  }

  if ((int32_t)(now - nextLine) >= 0) {
    nextLine += LINE_PERIOD_MS;
    if ((int32_t)(now - nextLine) > (int32_t)LINE_PERIOD_MS) {
      nextLine = now + LINE_PERIOD_MS;               // fell behind: skip slots, no burst
    }
    if (haveValue) {
      uint8_t st = status;
      if (st == ST_OK && !fresh) {
        st = ST_REPEAT;
      }
      char body[24];
      snprintf(body, sizeof(body), "T,%u,%d,%u", (unsigned)seq, (int)raw16, (unsigned)st);
      sendRecord(body);
      seq++;                                          // used even when the line was dropped
      fresh = false;
    }
  }
}
