<?xml version="1.0" encoding="UTF-8"?>
<Dimap_Document>
  <Metadata_Identification><METADATA_PROFILE>UNKNOWN_SENSOR</METADATA_PROFILE></Metadata_Identification>
  <Rational_Function_Model><Global_RFM><Direct_Model><SAMP_NUM_COEFF_1>0.1</SAMP_NUM_COEFF_1></Direct_Model></Global_RFM></Rational_Function_Model>
</Dimap_Document>
